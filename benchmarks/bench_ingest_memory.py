"""Peak memory of hashing and moving a generated 1 GB upload, against the process baseline.

Hashing and copying stream 1 MiB pieces, so the peak RSS should stay within a few MiB of the
baseline whatever the upload's size (issue 2 acceptance). Run:
    .venv/bin/python -m benchmarks.bench_ingest_memory [--gib 1.0]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import psutil

from storage.raw_store import CHUNK_BYTES, hash_upload, move_entry

MIB = 1 << 20


@contextmanager
def peak_rss() -> Iterator[Callable[[], int]]:
    """Sample this process's RSS every 5 ms; yields a function returning the peak so far."""
    process = psutil.Process()
    peak = [process.memory_info().rss]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.005):
            peak[0] = max(peak[0], process.memory_info().rss)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        yield lambda: peak[0]
    finally:
        done.set()
        thread.join()


def make_upload(folder: Path, total_bytes: int) -> dict[str, Path]:
    """An Aria-shaped upload: one big `.vrs` and a small MPS folder."""
    block = os.urandom(CHUNK_BYTES)
    vrs = folder / "big.vrs"
    with vrs.open("wb") as f:
        for i in range(total_bytes // CHUNK_BYTES):
            f.write(block[i % 251 :] + block[: i % 251])  # no two pieces alike
    mps = folder / "mps_big_vrs" / "slam"
    mps.mkdir(parents=True)
    (mps / "summary.json").write_text('{"info": "generated"}\n')
    return {"vrs": vrs, "mps": folder / "mps_big_vrs"}


def measure(label: str, baseline: int, work: Callable[[], object], size: int) -> None:
    start = time.perf_counter()
    with peak_rss() as peak:
        work()
    seconds = time.perf_counter() - start
    print(
        f"{label:<36} peak RSS {peak() / MIB:7.1f} MiB  (+{(peak() - baseline) / MIB:5.1f} MiB, "
        f"{peak() / baseline:.3f}x baseline)  {size / MIB / seconds:7.0f} MiB/s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--gib", type=float, default=1.0, help="upload size in GiB")
    args = parser.parse_args()
    size = int(args.gib * (1 << 30)) // CHUNK_BYTES * CHUNK_BYTES
    with tempfile.TemporaryDirectory(prefix="bench_ingest_") as tmp:
        root = Path(tmp)
        (root / "inbox").mkdir()
        entries = make_upload(root / "inbox", size)
        baseline = psutil.Process().memory_info().rss
        print(f"upload {size / MIB:.0f} MiB in {root}; baseline RSS {baseline / MIB:.1f} MiB")
        measure("sha256 (streamed)", baseline, lambda: hash_upload(entries), size)
        same_fs = root / "raw" / "big.vrs"
        measure(
            "move, same filesystem (rename)",
            baseline,
            lambda: move_entry(entries["vrs"], same_fs),
            size,
        )
        shm = Path("/dev/shm")
        if shm.is_dir() and shm.stat().st_dev != root.stat().st_dev:
            other = Path(tempfile.mkdtemp(prefix="bench_ingest_", dir=shm))
            try:
                measure(
                    "move, across filesystems (/dev/shm)",
                    baseline,
                    lambda: move_entry(same_fs, other / "big.vrs"),
                    size,
                )
            finally:
                shutil.rmtree(other)
        else:
            print("no second filesystem (/dev/shm) here: cross-filesystem move not measured")


if __name__ == "__main__":
    main()
