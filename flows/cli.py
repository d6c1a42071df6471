"""The `humanego` console command: imports each area's subcommands onto one Typer app."""

from flows.cli_app import app

# Each module registers its subcommands on `app` when imported.
# (ingest/recordings, synth/preview, preprocess/datasets, train/runs, evaluate/evals, serve, bench)

__all__ = ["app"]
