"""Today's preprocessing on each appearance preset (issue 33 item 1's baseline for items 2-3).

For every preset (sim_eval/appearance.py), what a new user would do: `humanego synth` N Serve
Bread uploads with `--set appearance=<preset>` (the same seed for every preset, so the layouts
and the hand are the same and only the appearance differs), `humanego ingest` and
`humanego preprocess --task serve_bread` in a fresh data dir; then count the recordings
accepted at ingest, the ones preprocessed into the dataset and the ones left out, with the
reasons the command printed, and per recording what its preset drew. With `--sheets DIR`,
one contact sheet per preset (`humanego preview` of its first upload) goes to DIR.
Run: `.venv/bin/python -m benchmarks.bench_appearance --recordings 3 --sheets /tmp/appearance`.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

TASK = "serve_bread"
HUMANEGO = [str(Path(sys.executable).parent / "humanego")]


def _run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([*HUMANEGO, *args], env=env, capture_output=True, text=True, check=False)


def measure(preset: str, recordings: int, seed: int, work: Path, sheets: Path | None) -> dict:
    """Synthesise, ingest and preprocess one preset's uploads in a data dir of its own."""
    inbox, data = work / preset / "inbox", work / preset / "data"
    env = {**os.environ, "HUMANEGO_DATA_DIR": str(data), "HUMANEGO_INBOX": str(inbox)}
    synth = _run(
        ["synth", "--task", TASK, "--episodes", str(recordings), "--seed", str(seed),
         "--out", str(inbox), "--set", f"appearance={preset}"],
        env,
    )  # fmt: skip
    if synth.returncode != 0:
        raise RuntimeError(f"synth {preset}: {synth.stderr.strip()}")
    if sheets is not None:
        first = inbox / TASK / f"synth_{TASK}_s{seed}_e0000"
        preview = _run(["preview", str(first), "--out", str(work / preset / "preview")], env)
        if preview.returncode != 0:
            raise RuntimeError(f"preview {preset}: {preview.stderr.strip()}")
        sheets.mkdir(parents=True, exist_ok=True)
        shutil.copy(work / preset / "preview" / f"{first.name}_preview.png",
                    sheets / f"{preset}_contact_sheet.png")  # fmt: skip
    ingest = _run(["ingest", "--inbox", str(inbox)], env)
    if ingest.returncode != 0:
        raise RuntimeError(f"ingest {preset}: {ingest.stderr.strip()}")
    rows = json.loads(_run(["recordings", "--json"], env).stdout)
    accepted = [r for r in rows if r["status"] == "accepted"]
    try:
        preprocess = _run(["preprocess", "--task", TASK], env)
    finally:
        _run(["server", "stop"], env)
    reasons = dict(re.findall(r"^error: recording (\w+): (.*)$", preprocess.stderr, re.MULTILINE))
    found = re.search(r"from (\d+) recording\(s\)", preprocess.stdout)
    return {
        "preset": preset,
        "recordings": recordings,
        "accepted": len(accepted),
        "preprocessed": int(found[1]) if found else 0,
        "left_out": len(reasons),
        "reasons": dict(Counter(reasons.values())),
        "each": [
            (r["original_name"], _drawn(Path(r["raw_path"])), reasons.get(r["id"], "preprocessed"))
            for r in sorted(accepted, key=lambda r: r["original_name"])
        ],
    }


def _drawn(recording: Path) -> str:
    """What the recording's appearance preset drew (its contact sheet's label)."""
    from sim_eval.ground_truth import read_ground_truth
    from sim_eval.preview import appearance_label

    return appearance_label(read_ground_truth(recording)).removeprefix("appearance: ")


def main() -> None:
    from sim_eval.appearance import APPEARANCES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=int, default=3, help="uploads per preset")
    parser.add_argument("--seed", type=int, default=0, help="humanego synth --seed")
    parser.add_argument("--presets", nargs="+", default=list(APPEARANCES), choices=APPEARANCES)
    parser.add_argument("--sheets", type=Path, default=None, help="contact sheets go here")
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_appearance_") as tmp:
        for preset in args.presets:
            results.append(measure(preset, args.recordings, args.seed, Path(tmp), args.sheets))
            r = results[-1]
            done = f"{r['preprocessed']} preprocessed, {r['left_out']} left out"
            print(f"{preset}: {r['accepted']}/{r['recordings']} accepted, {done}", flush=True)
    print("\n| preset | accepted at ingest | preprocessed | left out | why left out |")
    print("|---|---|---|---|---|")
    for r in results:
        why = "; ".join(f"{n} x {reason}" for reason, n in r["reasons"].items()) or "-"
        print(f"| {r['preset']} | {r['accepted']} of {r['recordings']} | {r['preprocessed']} "
              f"| {r['left_out']} | {why} |")  # fmt: skip
    print("\n| recording | drawn | outcome |")
    print("|---|---|---|")
    for r in results:
        for name, drawn, outcome in r["each"]:
            print(f"| {name} | {drawn} | {outcome} |")


if __name__ == "__main__":
    main()
