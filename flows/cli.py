"""The `humanego` console command: imports each area's subcommands onto one Typer app."""

import flows.cli_ingest  # noqa: F401
import flows.cli_preprocess  # noqa: F401
import flows.cli_synth  # noqa: F401
from flows.cli_app import app

# Each module registers its subcommands on `app` when imported.
# (ingest/recordings, synth/preview, preprocess/datasets, train/runs, evaluate/evals, serve, bench)

__all__ = ["app"]
