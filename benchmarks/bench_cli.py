"""How fast the command line answers (issue 29): `humanego --help`, a list command, and a
flow-running command (`ingest` on an empty inbox) on its first call, which starts the local
Prefect server, and on later calls, which reuse it; each against `python -c pass` measured in
the same run. Median of `--repeat` runs each, in a fresh data dir; the server is stopped after.
Run: `humanego bench cli [--repeat 5]`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HUMANEGO = str(Path(sys.executable).parent / "humanego")


def seconds(args: list[str], env: dict[str, str]) -> float:
    start = time.perf_counter()
    subprocess.run(args, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per command (median)")
    repeat = parser.parse_args(argv).repeat
    data_dir = tempfile.mkdtemp(prefix="bench_cli_")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env |= {"HUMANEGO_DATA_DIR": data_dir, "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("HUMANEGO_DATABASE_URL", None)

    def median(args: list[str]) -> float:
        return statistics.median(seconds(args, env) for _ in range(repeat))

    try:
        times = {
            "python -c pass": median([sys.executable, "-c", "pass"]),
            "humanego --help": median([HUMANEGO, "--help"]),
            "humanego recordings --json": median([HUMANEGO, "recordings", "--json"]),
            "humanego ingest (first: starts a server)": seconds([HUMANEGO, "ingest"], env),
            "humanego ingest (server reused)": median([HUMANEGO, "ingest"]),
        }
    finally:
        subprocess.run([HUMANEGO, "server", "stop"], env=env, check=False)
    floor = times["python -c pass"]
    print(f"{'command':<44}{'seconds':>9}{'x python':>10}")
    for name, value in times.items():
        print(f"{name:<44}{value:9.2f}{value / floor:10.1f}")


if __name__ == "__main__":
    main()
