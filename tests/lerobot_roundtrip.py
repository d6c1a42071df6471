"""What LeRobot itself reads from an export, run with .venv-lerobot's python
(scripts/lerobot_venv.sh) by tests/test_lerobot_export.py, which compares it with our dataset.

    lerobot_roundtrip.py EXPORT_DIR OUT.npz INDEX CHUNK

opens EXPORT_DIR with `LeRobotDataset` (offline) and writes to OUT.npz its length, fps, features,
episode boundaries, the item at INDEX, and the `delta_timestamps` slice of CHUNK future actions.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch


def allow_torchvision_without_its_ops() -> None:
    """PyPI's torchvision is a CUDA build: beside the CPU torch its C ops cannot load
    (libc10_cuda.so is missing), and its import then fails registering a fake kernel for two of
    them ("operator torchvision::nms does not exist"). LeRobot's dataset code never calls them,
    so declaring their schemas is enough to import it."""
    spec = importlib.util.find_spec("torchvision")
    library = Path(spec.submodule_search_locations[0]) / "_C.so"
    try:
        torch.ops.load_library(str(library))
    except OSError:
        for op in ("nms", "qnms"):
            torch.library.define(
                f"torchvision::{op}", "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor"
            )


def main(root: str, out: str, index: int, chunk: int) -> None:
    os.environ["HF_HUB_OFFLINE"] = "1"  # nothing to fetch: the export is local and whole
    allow_torchvision_without_its_ops()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    plain = LeRobotDataset("humanego/export", root=root)
    fps = plain.fps
    sliced = LeRobotDataset(
        "humanego/export", root=root, delta_timestamps={"action": [k / fps for k in range(chunk)]}
    )
    item = plain[index]
    chunked = sliced[index]
    episodes = sliced.meta.episodes
    meta = {
        "length": len(plain),
        "fps": fps,
        "num_episodes": plain.num_episodes,
        "features": plain.features,
        "task": item["task"],
        "episodes": [[int(e["dataset_from_index"]), int(e["dataset_to_index"])] for e in episodes],
    }
    frame = {f"frame/{k}": v.numpy() for k, v in item.items() if isinstance(v, torch.Tensor)}
    np.savez(
        out,
        meta=np.array(json.dumps(meta, default=list)),
        chunk=chunked["action"].numpy(),
        chunk_is_pad=chunked["action_is_pad"].numpy(),
        **frame,
    )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
