"""`humanego export ID --format lerobot --out DIR` (storage/lerobot_export.py)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import typer

from flows.cli.app import command, open_registry


class ExportFormat(StrEnum):
    LEROBOT = "lerobot"


@command("export")
def export_command(
    dataset_id: str = typer.Argument(..., help="dataset id (see `humanego datasets`)"),
    fmt: ExportFormat = typer.Option(..., "--format", help="the format to write"),
    out: Path = typer.Option(..., "--out", help="a new (or empty) folder to write it into"),
) -> None:
    """Write a dataset in another library's layout: `lerobot` is LeRobot's v3.0 dataset, which
    `LeRobotDataset(repo_id, root=DIR)` opens (README.md says what it holds)."""
    from tqdm import tqdm

    from storage.datasets import open_registered_dataset
    from storage.lerobot_export import check_export_target, export_lerobot

    check_export_target(out)  # before opening anything: a wrong folder fails at once
    with open_registry() as registry:
        dataset = open_registered_dataset(registry, dataset_id)
    with tqdm(total=dataset.info.num_episodes, desc=f"export {fmt}", unit="episode") as bar:
        export_lerobot(dataset, out, on_episode=bar.update)
    typer.echo(str(out))
