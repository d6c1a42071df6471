"""The `humanego` console command: one Typer app; each `flows/cli/<area>.py` adds its subcommands.

Importing a module registers its subcommands on `app` (see flows/cli/app.py): bench; evaluate,
evals, probe; ingest, recordings; preprocess, datasets; serve, watch, server; synth, preview;
train, runs.
"""

from flows.cli import (  # noqa: F401
    bench,
    evaluate,
    ingest,
    preprocess,
    serve,
    synth,
    train,
)
from flows.cli.app import app

__all__ = ["app"]
