"""The Typer application that every `flows/cli/<area>.py` module adds its subcommands to.

Bad input (a `HumanEgoError`) is printed as one line on stderr with exit code 1; tracebacks
are for bugs. List commands print a few named columns, or JSON and nothing else on stdout with
`--json`; `<list> show ID` prints one whole record. Only typer and the light storage modules are
imported here: `humanego --help` and the list commands must answer in under a second, so Prefect,
torch, MuJoCo and open3d are imported inside the commands that need them.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

import typer

from schemas.errors import HumanEgoError

if TYPE_CHECKING:
    from storage.registry import Registry

app = typer.Typer(
    name="humanego",
    help="HumanEgo: human egocentric video in, robot manipulation policies out.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

F = TypeVar("F", bound=Callable[..., Any])
Column = tuple[str, Callable[[dict[str, Any]], object]]  # header, value from a JSON row

# `--set key=value` on every command with parameters (DESIGN.md 4.7; schemas/overrides.py).
SET_HELP = "override a parameter: dotted key=value (repeatable; a bad key lists the known ones)"


def overrides_option() -> Any:
    return typer.Option([], "--set", help=SET_HELP)


def one_line_errors(fn: F) -> F:
    """`HumanEgoError`s raised by `fn` become one error line on stderr and exit code 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except HumanEgoError as error:
            typer.echo(f"error: {error}", err=True)
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]


def command(name: str | None = None, **settings: Any) -> Callable[[F], F]:
    """Register a subcommand on `app` with one-line errors; `settings` go to `Typer.command`."""

    def decorate(fn: F) -> F:
        app.command(name, **settings)(one_line_errors(fn))
        return fn

    return decorate


def list_command(
    name: str,
    help: str,
    rows: Callable[[Registry], list[dict[str, Any]]],
    columns: Sequence[Column],
    show: Callable[[Registry, str], dict[str, Any]],
) -> None:
    """`humanego NAME [--json]` lists `rows(registry)`; `humanego NAME show ID` prints
    `show(registry, ID)`."""
    group = typer.Typer(help=help, invoke_without_command=True, no_args_is_help=False)

    @group.callback()
    @one_line_errors
    def list_rows(
        ctx: typer.Context,
        as_json: bool = typer.Option(False, "--json", help="print a JSON list and nothing else"),
    ) -> None:
        if ctx.invoked_subcommand is None:
            with open_registry() as registry:
                listed = rows(registry)
            print_rows(listed, as_json, columns)

    @group.command("show")
    @one_line_errors
    def show_row(record_id: str = typer.Argument(..., help="the id to show")) -> None:
        """Print one whole record as JSON."""
        with open_registry() as registry:
            record = show(registry, record_id)
        sys.stdout.write(json.dumps(record, default=str, indent=2) + "\n")

    app.add_typer(group, name=name)


def print_rows(rows: Sequence[dict[str, Any]], as_json: bool, columns: Sequence[Column]) -> None:
    """A list command's rows: the whole JSON list (snake_case keys), or a table of `columns`."""
    if as_json:
        sys.stdout.write(json.dumps(list(rows), default=str) + "\n")
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(*(header for header, _ in columns))
    for row in rows:
        table.add_row(*(_cell(value(row)) for _, value in columns))
    Console().print(table)


def field(key: str) -> Callable[[dict[str, Any]], object]:
    return lambda row: row.get(key)


def _cell(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


@contextmanager
def open_registry() -> Iterator[Registry]:
    """The registry the settings name (imported here: `--help` needs neither)."""
    from storage.registry import Registry
    from storage.settings import get_settings

    with Registry.from_settings(get_settings()) as registry:
        yield registry


def configure_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
