"""`humanego ingest` and `humanego recordings`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from flows.cli.app import command, field, list_command
from schemas.errors import HumanEgoError, NotFoundError

if TYPE_CHECKING:
    from storage.registry import Registry


@command("ingest")
def ingest_command(
    inbox: Path | None = typer.Option(None, "--inbox", help="upload folder (default: settings)"),
) -> None:
    """Validate, store and register every complete upload in the inbox."""
    from flows.ingest import ingest
    from flows.service.local_server import use_server

    if inbox is not None and not inbox.is_dir():
        raise HumanEgoError(f"--inbox {inbox}: an existing folder of <task>/ upload folders")
    with use_server(heartbeats=False):  # seconds long: a crash shows as the command's own error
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


def _recordings(registry: Registry) -> list[dict]:
    return [recording.as_row() for recording in registry.recordings()]


def _recording(registry: Registry, recording_id: str) -> dict:
    row = registry.recording(recording_id)
    if row is None:
        raise NotFoundError(f"recording {recording_id!r}: not in the registry")
    return row.as_row()


list_command(
    "recordings",
    "List registered recordings: accepted ones, and rejections with their reason.",
    _recordings,
    [(c, field(c)) for c in ("id", "task", "status", "frames", "duration_s", "error")],
    _recording,
)
