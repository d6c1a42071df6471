"""The `humanego` console command: one Typer app; each `flows/cli/<area>.py` adds its subcommands.

Importing a module registers its subcommands on `app` (flows/cli/app.py): bench; evaluate, evals,
probe; export; ingest, recordings; preprocess, datasets; report; serve, watch, server; synth,
preview; study; train, runs.
"""

import atexit
import gc
import sys

# jsonschema, which Prefect imports, compiles rfc3987_syntax's Lark grammar for its "iri" format
# checker at import, about half of Prefect's import time (docs/results.md). No schema of ours
# uses that format, so the command line goes without the checker (jsonschema skips a missing one).
sys.modules.setdefault("rfc3987_syntax", None)  # type: ignore[arg-type]
# The interpreter's last garbage collection walks every object the libraries left, a good part of
# a list command's time. What is alive at exit is freed with the process anyway.
atexit.register(gc.freeze)

from flows.cli import (  # noqa: E402, F401
    bench,
    evaluate,
    export,
    ingest,
    preprocess,
    report,
    serve,
    study,
    synth,
    train,
)
from flows.cli.app import app  # noqa: E402

__all__ = ["app"]
