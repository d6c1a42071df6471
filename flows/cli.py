"""The `humanego` console command: imports each area's subcommands onto one Typer app."""

import flows.cli_bench
import flows.cli_evaluate
import flows.cli_ingest
import flows.cli_preprocess
import flows.cli_serve
import flows.cli_synth
import flows.cli_train  # noqa: F401
from flows.cli_app import app

# Each module registers its subcommands on `app` when imported.
# (ingest/recordings, synth/preview, preprocess/datasets, train/runs, evaluate/evals, serve, bench)

__all__ = ["app"]
