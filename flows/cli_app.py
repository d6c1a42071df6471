"""The Typer application that every `flows/cli_*.py` module adds its subcommands to.

Bad input (a `HumanEgoError`) is printed as one line on stderr with exit code 1; tracebacks
are for bugs. List commands print JSON and nothing else on stdout when given `--json`.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import typer

from schemas.errors import HumanEgoError

app = typer.Typer(
    name="humanego",
    help="HumanEgo: human egocentric video in, robot manipulation policies out.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

F = TypeVar("F", bound=Callable[..., Any])


def command(name: str | None = None, **settings: Any) -> Callable[[F], F]:
    """Register a subcommand whose `HumanEgoError`s become one error line and exit code 1;
    `settings` go to `typer.Typer.command`."""

    def decorate(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            try:
                return fn(*args, **kwargs)
            except HumanEgoError as error:
                typer.echo(f"error: {error}", err=True)
                raise typer.Exit(1) from None

        app.command(name, **settings)(wrapper)
        return fn

    return decorate


def print_rows(rows: Sequence[dict[str, Any]], as_json: bool, columns: Sequence[str]) -> None:
    """Print a list command's rows: a JSON list (snake_case keys) or a rich table."""
    if as_json:
        sys.stdout.write(json.dumps(list(rows), default=str) + "\n")
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(*columns)
    for row in rows:
        table.add_row(*("" if row.get(c) is None else str(row.get(c)) for c in columns))
    Console().print(table)


def configure_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
