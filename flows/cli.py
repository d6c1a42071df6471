"""The `humanego` console command: one Typer app; each `flows/cli_*.py` module adds its subcommands.

Importing a module registers its subcommands on `app` (see flows/cli_app.py): bench; evaluate,
evals; ingest, recordings; preprocess, datasets; serve, watch; synth, preview; train, runs.
"""

from flows import (  # noqa: F401
    cli_bench,
    cli_evaluate,
    cli_ingest,
    cli_preprocess,
    cli_serve,
    cli_synth,
    cli_train,
)
from flows.cli_app import app

__all__ = ["app"]
