"""How well any single-frame policy can foresee the synthetic demonstrator's next chunk.

A task's human script (`SimTask.script`, e.g. sim_eval/tasks/serve_bread.py) draws dwell
times, via points, the hover point, the lift height and the place point at random. One frame
does not show the draws the motion has not expressed yet, so the next 50 frames are uncertain
given it, and the chunk position error of the offline metrics (tasks/policy/metrics.py) has
a floor that no model reaches under. This module estimates it for one synthetic episode.

The estimate is a kernel one. Rescript the episode many times with the same scene and the
same head motion (the frame shows the head's view), every draw that leaves the head alone
fresh. At a frame of the real episode, take the sample frames whose state, as one frame shows
it, lies within a radius of the frame's. The state is the pinch position, its rotation, the
hand's opening and the held object's position. Their next `horizon` frames, moved to start at
the frame's pinch position, sample p(chunk | state). A least-squares fit linear in the state
offset takes out how the chunk changes across the kernel, and the residuals give two floors:

- `mean`: E|x - E[x | state]|, the error of the best deterministic prediction (the plan the
  robot executes, from x0 = 0, is one);
- `sampled`: E|x - x'| for x, x' drawn independently given the state, the error of a perfect
  sampler from noise (the issue's metric).

The fit leaves the kernel's curvature: a wider radius still reads a little more spread, and a
narrower one covers fewer frames (NaN where too few sample frames fall inside it; `coverage`).
The true pinch track has no tracking noise, and the retargeted labels do (3-5 mm from the true
pinch), so a real policy errs more still.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial import cKDTree

from sim_eval.demonstration import Demonstration, DemoParams
from sim_eval.scenes import SceneCondition, SceneLayout
from sim_eval.tasks import get_task


class FloorParams(BaseModel):
    demos: int = Field(3000, ge=2)  # rescripted demonstrations of the episode
    # Kernel radii in the scaled state space below. A wider one covers more frames and counts
    # more of the chunks' change across the kernel as spread: on the frames both covered, of
    # one episode, 0.75 gave a 17% lower floor than 3.0 (3000 demonstrations).
    radii: tuple[float, ...] = (0.75, 3.0)
    # One unit of the radius: 1 cm of pinch or held-object position, 0.05 of opening, 0.1 in
    # the rotation matrix's first two columns (about 6 degrees).
    position_scale_m: float = Field(0.01, gt=0.0)
    opening_scale: float = Field(0.05, gt=0.0)
    rotation_scale: float = Field(0.1, gt=0.0)


@dataclass(frozen=True)
class ChunkFloor:
    mean_m: np.ndarray  # (N,) floor of a deterministic prediction; NaN where uncovered
    sampled_m: np.ndarray  # (N,) floor of a perfect sampler; NaN where uncovered

    @property
    def coverage(self) -> float:
        return float(np.mean(np.isfinite(self.mean_m))) if len(self.mean_m) else 0.0


class _ReplayDivergedError(Exception):
    """A replayed script asked for another kind of draw than the recording holds."""


class _ReplayedDraws:
    """Stands in for the script's np.random.Generator. Without `recorded` it passes draws
    through from `source` and records them; with it, it replays them, except the calls whose
    index is in `fresh`, which `source` draws anew."""

    def __init__(
        self,
        source: np.random.Generator,
        recorded: list[tuple[str, Any]] | None = None,
        fresh: frozenset[int] = frozenset(),
    ) -> None:
        self._source, self._recorded, self._fresh = source, recorded, fresh
        self.log: list[tuple[str, Any]] = []

    def __getattr__(self, method: str) -> Any:
        def draw(*args: Any, **kwargs: Any) -> Any:
            i = len(self.log)
            if self._recorded is not None and (
                i >= len(self._recorded) or self._recorded[i][0] != method
            ):
                raise _ReplayDivergedError
            if self._recorded is None or i in self._fresh:
                value = getattr(self._source, method)(*args, **kwargs)
            else:
                value = self._recorded[i][1]
            self.log.append((method, value))
            return value

        return draw


def _frame_times(demo: Demonstration, fps: float) -> np.ndarray:
    return np.arange(demo.num_frames(fps)) / fps


def manipulation_frames(demo: Demonstration, fps: float) -> np.ndarray:
    """Frame indices from the start of the manipulation phase to the end of the recording."""
    start = next(a for name, a, _ in demo.phase_bounds if name == "manipulation")
    return np.flatnonzero(_frame_times(demo, fps) >= start)


def _track(demo: Demonstration, fps: float, p: FloorParams) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) pinch positions and (N, 13) scaled single-frame states at the frame times."""
    t = _frame_times(demo, fps)
    T, opening = demo.pinch_pose(t)
    held = demo.object_poses(t)[demo.held_object][:, :3, 3]
    state = np.concatenate(
        [
            T[:, :3, 3] / p.position_scale_m,
            held / p.position_scale_m,
            opening[:, None] / p.opening_scale,
            T[:, :3, :2].reshape(len(t), 6) / p.rotation_scale,
        ],
        axis=1,
    )
    return T[:, :3, 3], state


def _displacements(pos: np.ndarray, frames: np.ndarray, horizon: int) -> np.ndarray:
    """(len(frames), horizon, 3) motion from each frame over its next frames, NaN past the end."""
    ahead = frames[:, None] + np.arange(horizon)
    out = pos[np.minimum(ahead, len(pos) - 1)] - pos[frames][:, None]
    out[ahead >= len(pos)] = np.nan
    return out


def _rescript(
    layout: SceneLayout,
    draws: _ReplayedDraws,
    head: np.ndarray,
    fps: float,
    demo_params: DemoParams | None,
) -> Demonstration | None:
    """The demonstration the draws script, or None where it moves the head otherwise than
    `head` (the real episode's head track at its frame times) over the frames both have."""
    try:
        sample = get_task(layout.task).script(layout, draws, demo_params)  # type: ignore[arg-type]
    except _ReplayDivergedError:
        return None
    t = _frame_times(sample, fps)[: len(head)]
    same = np.allclose(sample.T_world_rgb(t), head[: len(t)], rtol=0.0, atol=1e-9)
    return sample if same else None


def _hidden_draws(
    layout: SceneLayout,
    recorded: list[tuple[str, Any]],
    head: np.ndarray,
    fps: float,
    demo_params: DemoParams | None,
    rng: np.random.Generator,
) -> frozenset[int]:
    """Indices of the draws that leave the head track alone, each redrawn twice."""
    return frozenset(
        i
        for i in range(len(recorded))
        if all(
            _rescript(layout, _ReplayedDraws(rng, recorded, frozenset([i])), head, fps, demo_params)
            for _ in range(2)
        )
    )


def chunk_floor(
    task: str,
    seed: int,
    frames: np.ndarray,
    rng: np.random.Generator,
    *,
    fps: float,
    horizon: int,
    params: FloorParams | None = None,
    condition: SceneCondition | None = None,
    demo_params: DemoParams | None = None,
    end: int | None = None,
) -> dict[float, ChunkFloor]:
    """Floors of the chunk position error at `frames` of the synthetic episode that
    `sim_eval.synth.generate_episode` scripts from `seed`, over each frame's next `horizon`
    frames before `end` (the metric masks past an episode's end; default: the recording's),
    one estimate per kernel radius of `params.radii`."""
    p = params or FloorParams()
    frames = np.asarray(frames, dtype=np.int64)
    episode_rng = np.random.default_rng(seed)
    sim = get_task(task)
    layout = sim.sample_layout(episode_rng, condition)
    recording = _ReplayedDraws(episode_rng)
    demo = sim.script(layout, recording, demo_params)  # type: ignore[arg-type]
    head = demo.T_world_rgb(_frame_times(demo, fps))
    hidden = _hidden_draws(layout, recording.log, head, fps, demo_params, rng)
    _, state = _track(demo, fps, p)

    bank_state, bank_motion = [], []
    for _ in range(p.demos):
        # Rejection: a redrawn branch (the sweep's kind) can still move the head elsewhere.
        sample = _rescript(
            layout, _ReplayedDraws(rng, recording.log, hidden), head, fps, demo_params
        )
        if sample is None:
            continue
        sample_pos, sample_state = _track(sample, fps, p)
        idx = manipulation_frames(sample, fps)
        bank_state.append(sample_state[idx])
        bank_motion.append(_displacements(sample_pos, idx, horizon))
    bank = np.concatenate(bank_state)
    tree = cKDTree(bank)
    motion = np.concatenate(bank_motion)
    steps_left = np.clip((len(state) if end is None else end) - frames, 1, horizon)
    return {
        radius: _floor_at(radius, tree, bank, motion, state[frames], steps_left, rng)
        for radius in p.radii
    }


def _floor_at(
    radius: float,
    tree: cKDTree,
    bank: np.ndarray,
    motion: np.ndarray,
    states: np.ndarray,
    steps_left: np.ndarray,
    rng: np.random.Generator,
) -> ChunkFloor:
    mean, sampled = np.full(len(states), np.nan), np.full(len(states), np.nan)
    for j, (state, steps) in enumerate(zip(states, steps_left, strict=True)):
        near = np.asarray(tree.query_ball_point(state, radius), dtype=np.int64)
        ahead = motion[near, :steps].reshape(len(near), steps * 3)
        keep = np.isfinite(ahead).all(axis=1)
        residual = _local_linear_residuals(bank[near[keep]] - state, ahead[keep])
        if residual is None:
            continue
        residual = residual.reshape(len(residual), steps, 3)
        mean[j] = np.linalg.norm(residual, axis=-1).mean()
        pairs = rng.permutation(len(residual))[: 2 * (len(residual) // 2)].reshape(2, -1)
        sampled[j] = np.linalg.norm(residual[pairs[0]] - residual[pairs[1]], axis=-1).mean()
    return ChunkFloor(mean_m=mean, sampled_m=sampled)


def _local_linear_residuals(offsets: np.ndarray, ahead: np.ndarray) -> np.ndarray | None:
    """Residuals of the neighbours' chunks (n, D) after a least-squares fit that is linear in
    their state offsets (n, S) from the frame: the kernel's width would otherwise count the
    chunks' change across it as spread. Scaled by sqrt(n / (n - S - 1)), the fit's degrees of
    freedom; None with fewer than 3 neighbours per fitted coefficient."""
    n, dims = len(offsets), offsets.shape[1] + 1
    if n < 3 * dims:
        return None
    design = np.concatenate([np.ones((n, 1)), offsets], axis=1)
    coef, *_ = np.linalg.lstsq(design, ahead, rcond=None)
    return (ahead - design @ coef) * np.sqrt(n / (n - dims))
