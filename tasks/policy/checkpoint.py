"""Training checkpoints without pickle (DESIGN.md 7): safetensors for the raw weights, the EMA
weights and the AdamW state; JSON for everything else (step, schedule, config, dataset id,
normalisation stats, metrics so far).

    <run_dir>/checkpoint/
      model.safetensors  ema.safetensors  optimizer.safetensors  state.json

A new checkpoint is written beside the old one and swapped in by renames, so a run killed while
saving still has its previous checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from schemas.errors import NotFoundError

CHECKPOINT = "checkpoint"
STATE = "state.json"


def checkpoint_dir(path: Path) -> Path:
    """The checkpoint folder of a run folder, or `path` itself if it is one."""
    path = Path(path)
    if (path / STATE).is_file():
        return path
    if (path / CHECKPOINT / STATE).is_file():
        return path / CHECKPOINT
    raise NotFoundError(f"{path}: no checkpoint ({CHECKPOINT}/{STATE} expected)")


def _tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}


def optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list]:
    """AdamW state as flat tensors `<param index>.<name>`, and the JSON-able param groups."""
    state = optimizer.state_dict()
    flat = {
        f"{index}.{name}": value.detach().contiguous().cpu()
        for index, per_param in state["state"].items()
        for name, value in per_param.items()
    }
    return flat, state["param_groups"]


def load_optimizer(optimizer: torch.optim.Optimizer, flat: dict[str, torch.Tensor], groups: list):
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in flat.items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def save_checkpoint(
    run_dir: Path,
    model: torch.nn.Module,
    ema: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    state: dict[str, Any],
) -> Path:
    """Write the checkpoint atomically; `state` must be JSON-able."""
    run_dir = Path(run_dir)
    final, tmp, old = run_dir / CHECKPOINT, run_dir / ".checkpoint.tmp", run_dir / ".checkpoint.old"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(_tensors(model), tmp / "model.safetensors")
    save_file(_tensors(ema), tmp / "ema.safetensors")
    flat, groups = optimizer_tensors(optimizer)
    save_file(flat, tmp / "optimizer.safetensors")
    (tmp / STATE).write_text(json.dumps({**state, "optimizer_param_groups": groups}, indent=1))
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def read_state(path: Path) -> dict[str, Any]:
    return json.loads((checkpoint_dir(path) / STATE).read_text())


def load_weights(path: Path, which: str = "ema") -> dict[str, torch.Tensor]:
    """The `ema` (for evaluation and deployment) or `model` (raw) weights of a checkpoint."""
    return load_file(checkpoint_dir(path) / f"{which}.safetensors")


def read_training_state(path: Path) -> dict[str, Any]:
    """What a resume needs, as CPU tensors and JSON: `model`, `ema` and `optimizer` tensors and
    `state` (state.json). Rank 0 reads it and sends it to the other ranks of a DDP run."""
    folder = checkpoint_dir(path)
    return {
        "state": read_state(folder),
        "model": load_file(folder / "model.safetensors"),
        "ema": load_file(folder / "ema.safetensors"),
        "optimizer": load_file(folder / "optimizer.safetensors"),
    }


def restore_training_state(
    saved: dict[str, Any],
    model: torch.nn.Module,
    ema: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
) -> dict[str, Any]:
    """Restore raw weights, EMA weights and optimiser state in place; return state.json."""
    state = dict(saved["state"])
    model.load_state_dict(saved["model"])
    ema.load_state_dict(saved["ema"])
    groups = state.pop("optimizer_param_groups")
    load_optimizer(optimizer, saved["optimizer"], groups)
    return state
