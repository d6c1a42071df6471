"""`humanego synth` (synthetic demonstrations into an inbox) and `humanego preview`."""

from __future__ import annotations

from pathlib import Path

import typer

from flows.cli.app import command, overrides_option
from schemas.constants import DEFAULT_TASK
from schemas.errors import HumanEgoError


@command("synth")
def synth_command(
    task: str = typer.Option(DEFAULT_TASK, "--task", help="task name (an inbox subfolder)"),
    episodes: int = typer.Option(1, "--episodes", min=1, help="number of uploads to write"),
    seed: int = typer.Option(0, "--seed", help="same seed, identical files"),
    out: Path = typer.Option(..., "--out", help="inbox root: uploads go to <out>/<task>/"),
    clean: bool = typer.Option(False, "--clean", help="no MPS noise, drops or drift"),
    workers: int = typer.Option(2, "--workers", min=1, help="parallel processes"),
    overrides: list[str] = overrides_option(),
) -> None:
    """Write synthetic Aria-format demonstrations (frames recordings with ground truth);
    `--set` changes any rendering, timing, noise or script parameter (SynthParams)."""
    from rich.progress import Progress

    from schemas.overrides import apply_overrides
    from sim_eval.synth import SynthParams, generate_uploads

    params = apply_overrides(SynthParams(), overrides)
    with Progress() as progress:
        bar = progress.add_task(f"{task}: episodes", total=episodes)
        paths = generate_uploads(
            task,
            episodes,
            seed,
            out,
            clean=clean,
            workers=workers,
            params=params,
            on_done=lambda _: progress.advance(bar),
        )
    for path in paths:
        typer.echo(str(path))


@command("preview")
def preview_command(
    path: Path | None = typer.Argument(None, help="a recording (frames folder or Aria upload)"),
    out: Path | None = typer.Option(None, "--out", help="output folder (default: beside PATH)"),
    dataset: str | None = typer.Option(None, "--dataset", help="a dataset id, instead of PATH"),
    episode: int = typer.Option(0, "--episode", min=0, help="the dataset's episode index"),
) -> None:
    """Write a contact sheet (PNG) and a Rerun recording (.rrd) of one recording; with
    --dataset, a raw | mask | inpainted | rendered MP4 and an .rrd of one episode."""
    if (path is None) == (dataset is None):
        raise HumanEgoError("preview: give exactly one of PATH or --dataset ID")
    if dataset is not None:
        from flows.cli.visual import preview_dataset_episode

        for written in preview_dataset_episode(dataset, episode, out):
            typer.echo(str(written))
        return
    from sim_eval.preview import write_preview

    for written in write_preview(path, out or path.parent):
        typer.echo(str(written))
