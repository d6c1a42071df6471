"""`humanego bench [NAME]`: list or run the benchmarks in `benchmarks/bench_<name>.py`.

Benchmarks print ratios against a baseline measured in the same process (DESIGN.md 8); each
runs in its own interpreter so that one's imports and threads do not skew another's timings.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import typer

from flows.cli.app import command
from schemas.errors import HumanEgoError

BENCHMARKS_DIR = Path(__file__).resolve().parents[2] / "benchmarks"


def available_benchmarks() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in BENCHMARKS_DIR.glob("bench_*.py"))


# Unknown options (`--run RUN`) are the benchmark's own and go on to it with the arguments.
@command("bench", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
def bench(
    name: str = typer.Argument(None, help="benchmark to run; omit to list them"),
    args: list[str] = typer.Argument(None, help="arguments passed on to the benchmark"),
) -> None:
    """Run one benchmark (or list them); extra arguments go to the benchmark itself."""
    names = available_benchmarks()
    if name is None:
        typer.echo("\n".join(names))
        return
    if name not in names:
        raise HumanEgoError(f"unknown benchmark {name!r}: expected one of {', '.join(names)}")
    cmd = [sys.executable, "-m", f"benchmarks.bench_{name}", *(args or [])]
    result = subprocess.run(cmd, cwd=BENCHMARKS_DIR.parent, check=False)
    raise typer.Exit(result.returncode)
