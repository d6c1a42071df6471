"""`humanego report RUN`: a training run's one-page HTML report (tasks/report.py)."""

from __future__ import annotations

from pathlib import Path

import typer

from flows.cli.app import command, open_registry


@command("report")
def report_command(
    run: str = typer.Argument(..., help="training run id (see `humanego runs`)"),
    out: Path | None = typer.Option(None, "--out", help="the HTML file [RUN_DIR/report.html]"),
) -> None:
    """Write a run's report: config, curves, offline metrics, success per condition, failure
    modes with a thumbnail of each failed trial (the newest evaluation of each condition)."""
    from storage.evaluations import evaluations
    from storage.training_runs import training_run
    from tasks.artifacts import latest_per_condition
    from tasks.report import failure_thumbnails, report_html

    with open_registry() as registry:
        row = training_run(registry, run)
        shown = latest_per_condition(evaluations(registry, run))
    page = report_html(row, shown, failure_thumbnails(shown))
    path = out if out is not None else Path(row.run_dir) / "report.html"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page)
    typer.echo(str(path))
