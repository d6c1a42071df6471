"""Training on several processes (issue 34 item 4): PyTorch DDP through torch.distributed, with
torchrun's conventions (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT), gloo on CPU
and NCCL on CUDA (one GPU per process).

An N-process run takes the optimisation steps of a 1-process run of the same global batch
(`train.batch_size`), to float rounding. Each rank trains on a contiguous share of every batch;
it draws the whole batch's randomness (the augmentation stream of (seed, epoch, batch), so each
sample's augmentation is its own and no two ranks apply the same; the flow noise and times of
(seed, step)) and keeps its rows. Each masked mean divides by the whole batch's count, so DDP's
average of the ranks' gradients is the 1-process gradient. Dropout, the only draw inside the
network, comes from a stream of (seed, step, rank); with dropout on (the `paper` profile) an
N-process run is a different draw from the same distribution, not the 1-process run.

Rank 0 alone writes (checkpoints, offline metrics, the flow's registry rows) and reads the run
folder: it sends the other ranks the job (dataset path, config) and, on resume, the checkpoint.
`fit_policy(nproc=N)` runs rank 0 in the calling process, where the flow's callbacks live, and
spawns ranks 1..N-1; under an external torchrun every process joins the group its environment
names.
"""

from __future__ import annotations

import importlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from schemas.errors import HumanEgoError
from tasks.policy.config import LossConfig, PolicyConfig
from tasks.policy.flow_matching import flow_noise, training_loss

StepLoss = Callable[[dict[str, Tensor], int], tuple[Tensor, float, dict[str, float]]]
"""(this rank's batch, step) -> (loss to back-propagate, the whole batch's loss, its parts)."""


def torchrun_world() -> int:
    """WORLD_SIZE when torchrun (or another launcher with its conventions) started us, else 1."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def torchrun_rank() -> int:
    return int(os.environ.get("RANK", "0"))


def check_nproc(nproc: int, cfg: PolicyConfig, device: torch.device | None = None) -> None:
    """One clear line for a process count that cannot train `cfg`."""
    if nproc < 1:
        raise HumanEgoError(f"--nproc {nproc}: at least 1 process expected")
    world = torchrun_world()
    if world > 1 and nproc != 1:
        raise HumanEgoError(
            f"--nproc {nproc}: torchrun started this process (WORLD_SIZE={world}) and sets the "
            "number of processes; leave --nproc out"
        )
    world = max(world, nproc)
    if world > cfg.train.batch_size:
        raise HumanEgoError(
            f"--nproc {world}: more processes than train.batch_size={cfg.train.batch_size}; "
            "each process trains on a share of the batch"
        )
    gpus = torch.cuda.device_count()
    if device is not None and device.type == "cuda" and nproc > gpus:
        raise HumanEgoError(f"--nproc {nproc}: {gpus} GPU(s) here; one process per GPU")


@dataclass(frozen=True)
class Ranks:
    """This process's place in the group, and the collectives training needs."""

    rank: int
    world: int
    device: torch.device

    @property
    def writer(self) -> bool:
        return self.rank == 0

    def share(self, batch_size: int) -> slice:
        """This rank's rows of a batch: contiguous, sizes differing by at most one."""
        return slice(
            self.rank * batch_size // self.world, (self.rank + 1) * batch_size // self.world
        )

    def mean(self, total: Tensor, count: Tensor) -> Tensor:
        """This rank's share of the whole batch's masked mean, world * local sum / global
        count: DDP averages the ranks' gradients, which makes it the mean's gradient."""
        dist.all_reduce(count)
        return total * self.world / count.clamp_min(1.0)

    def average(self, values: dict[str, float]) -> dict[str, float]:
        """The mean over ranks of each value (the whole batch's loss parts, from the shares)."""
        tensor = torch.tensor(list(values.values()), dtype=torch.float64, device=self.device)
        dist.all_reduce(tensor)
        return dict(zip(values, (tensor / self.world).tolist(), strict=True))

    def from_writer(self, obj: Any) -> Any:
        """Rank 0's `obj` on every rank (pickled; only between the processes of one run)."""
        box = [obj if self.writer else None]
        dist.broadcast_object_list(box, src=0, device=self.device)
        return box[0]

    def dropout_seed(self, seed: int, step: int) -> int:
        """Dropout's stream of (seed, step, rank): no two ranks draw the same masks."""
        return int(np.random.SeedSequence([seed, step, self.rank]).generate_state(1)[0])

    def step_loss(self, model: nn.Module, cfg: LossConfig, batch_size: int, seed: int) -> StepLoss:
        """The DDP-wrapped loss of this rank's rows of each `batch_size` batch."""
        shard = _ShareLoss(model, cfg, self, batch_size, seed)
        ids = [self.device.index] if self.device.type == "cuda" else None
        # Static graph: an ablation's unused parameters (model.use_image=off) need no search.
        # The buffers are constants (position embeddings): no broadcast of them every step.
        return nn.parallel.DistributedDataParallel(
            shard, device_ids=ids, static_graph=True, forward_sync_buffers=False
        )


class _ShareLoss(nn.Module):
    """The loss as a module's forward: DDP synchronises gradients of its forward calls only."""

    def __init__(
        self, model: nn.Module, cfg: LossConfig, ranks: Ranks, batch_size: int, seed: int
    ) -> None:
        super().__init__()
        self.model, self.cfg, self.ranks = model, cfg, ranks
        self.batch_size, self.seed = batch_size, seed

    def forward(
        self, batch: dict[str, Tensor], step: int
    ) -> tuple[Tensor, float, dict[str, float]]:
        # The caller seeded the torch RNG from (seed, step): the whole batch's noise, then ours.
        x1 = batch["action"]
        x0, t = flow_noise(torch.Size((self.batch_size, *x1.shape[1:])), x1.device)
        rows = self.ranks.share(self.batch_size)
        torch.manual_seed(self.ranks.dropout_seed(self.seed, step))
        loss, parts = training_loss(
            self.model, batch, self.cfg, self.ranks.mean, (x0[rows], t[rows])
        )
        parts = self.ranks.average(parts)
        return loss, sum(parts.values()), parts


def rank_device(device_type: str, local_rank: int) -> torch.device:
    return torch.device("cuda", local_rank) if device_type == "cuda" else torch.device("cpu")


def _backend(device: torch.device) -> str:
    return "nccl" if device.type == "cuda" else "gloo"


@contextmanager
def joined(device_type: str) -> Iterator[Ranks]:
    """Join the process group the environment names (torchrun's, or `spawned`'s workers)."""
    device = rank_device(device_type, int(os.environ.get("LOCAL_RANK", "0")))
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(_backend(device))
    try:
        yield Ranks(dist.get_rank(), dist.get_world_size(), device)
    finally:
        dist.destroy_process_group()


@contextmanager
def spawned(nproc: int, device_type: str, worker: Callable[[str], None]) -> Iterator[Ranks]:
    """Rank 0 of `nproc` in this process; ranks 1..nproc-1 started on this machine as fresh
    interpreters (as torchrun starts them, so no main module is re-imported), each running
    `worker(device_type)` under torchrun's environment. They end with rank 0: a worker that
    fails breaks rank 0's next collective (gloo), and rank 0's failure stops them."""
    device = rank_device(device_type, 0)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    # A free port, and a multi-tenant store server on it that the group's rendezvous reuses.
    store = dist.TCPStore("127.0.0.1", 0, is_master=True, wait_for_workers=False, multi_tenant=True)
    target = f"{worker.__module__}:{worker.__qualname__}"
    code = f"from {__name__} import run_worker; run_worker({target!r}, {device_type!r})"
    workers = []
    for rank in range(1, nproc):
        env = os.environ | {
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(store.port),
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "WORLD_SIZE": str(nproc),
            "LOCAL_WORLD_SIZE": str(nproc),
            # The workers import this process's code, wherever it was found.
            "PYTHONPATH": os.pathsep.join(path for path in sys.path if path),
        }
        workers.append(subprocess.Popen([sys.executable, "-c", code], env=env))
    try:
        _wait_for_workers(store, workers)
        address = f"tcp://127.0.0.1:{store.port}"
        dist.init_process_group(_backend(device), init_method=address, rank=0, world_size=nproc)
        yield Ranks(0, nproc, device)
    except BaseException as error:
        _stop(workers, grace_s=0.5)
        failed = [p.returncode for p in workers if p.returncode not in (0, -signal.SIGTERM)]
        if failed and not isinstance(error, KeyboardInterrupt):  # Ctrl-C stops them all
            raise RuntimeError(f"a training process failed (exit codes {failed})") from error
        raise
    else:
        _stop(workers, grace_s=60.0)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


_READY = "humanego/ready/"  # a worker's store key once it has imported its code


def _wait_for_workers(store: dist.TCPStore, workers: list[subprocess.Popen]) -> None:
    """Until every worker has started: one that dies first (a broken import) is an error here,
    not a wait of the process group's 30-minute timeout."""
    for rank, process in enumerate(workers, start=1):
        while not store.check([f"{_READY}{rank}"]):
            if process.poll() is not None:
                raise RuntimeError(f"training process {rank} exited with {process.returncode}")
            time.sleep(0.05)


def _stop(workers: list[subprocess.Popen], grace_s: float) -> None:
    for process in workers:
        try:
            process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            process.terminate()
            process.wait()


def run_worker(target: str, device_type: str) -> None:
    """A spawned rank's entry point: `target` ("module:function") under torchrun's environment."""
    module, name = target.split(":")
    worker = getattr(importlib.import_module(module), name)
    store = dist.TCPStore(
        os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), is_master=False
    )
    store.set(f"{_READY}{os.environ['RANK']}", "1")
    worker(device_type)
