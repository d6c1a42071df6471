"""`humanego ingest` and `humanego recordings`."""

from __future__ import annotations

from pathlib import Path

import typer

from flows.cli_app import command, print_rows
from schemas.errors import HumanEgoError
from storage.registry import Registry
from storage.settings import get_settings

RECORDING_COLUMNS = ("id", "task", "status", "frames", "duration_s", "error")


@command("ingest")
def ingest_command(
    inbox: Path | None = typer.Option(None, "--inbox", help="upload folder (default: settings)"),
) -> None:
    """Validate, store and register every complete upload in the inbox."""
    from flows.ingest import ingest
    from flows.prefect_local import local_prefect

    if inbox is not None and not inbox.is_dir():
        raise HumanEgoError(f"--inbox {inbox}: an existing folder of <task>/ upload folders")
    settings = get_settings()
    with local_prefect(settings):
        summary = ingest(str(inbox) if inbox is not None else None)
    for result in summary.results:
        if result.outcome == "rejected":
            typer.echo(f"error: {result.task}/{result.name}: {result.error}", err=True)
    typer.echo(
        f"accepted {summary.accepted}, rejected {summary.rejected}, "
        f"duplicates {summary.duplicates}, skipped {summary.skipped}"
    )
    if summary.rejected:
        raise typer.Exit(1)


@command("recordings")
def recordings_command(
    as_json: bool = typer.Option(False, "--json", help="print a JSON list and nothing else"),
) -> None:
    """List registered recordings: accepted ones and rejections with their reason."""
    registry = Registry.from_settings(get_settings())
    rows = [recording.as_row() for recording in registry.recordings()]
    registry.close()
    print_rows(rows, as_json, RECORDING_COLUMNS)
