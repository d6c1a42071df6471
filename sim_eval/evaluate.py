"""Zero-shot evaluation on the simulated robot (paper section 4.3, appendix G): N seeded trials
of one task under one condition, each with an MP4 and an MCAP log, and the success rate with
its 95% Wilson interval and the failure breakdown.

The loop of one trial, at 10 Hz of simulated time (appendix G.3):
    frame -> frontend (mask, inpaint, render, tokens) -> plan (K = 50) -> controller
    (waypoint, blend, EMA/SLERP, cage, grasp rule) -> hand–eye + IK -> joint targets -> physics
The task (`sim_eval.tasks.get_task`) brings the scene, the success check and its failure modes.
An agent is a trained policy (`tasks.policy.inference.Policy`, loaded from a run) or the task's
scripted oracle (`sim_eval.oracle`), which reads the true object poses and needs no frontend.
The policy plans every cycle as in the paper; `plan_every` > 1 (a CPU too slow for 10 Hz)
lets the controller execute the stored trajectory between plans.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, Field

from schemas.constants import DEFAULT_TASK
from schemas.errors import HumanEgoError
from schemas.geometry import rot6d_from_matrix
from sim_eval.controller import Chunk, ChunkController, ControllerParams
from sim_eval.env import EnvParams, RobotCommand, RobotEnv, RobotObservation
from sim_eval.frontend import (
    FrontendOutput,
    FrontendParams,
    OracleSegmentationDetector,
    RobotFrontend,
)
from sim_eval.mcap_log import RolloutLog
from sim_eval.robot import SEG_ARM, SEG_FIRST_OBJECT
from sim_eval.scenes import get_condition
from sim_eval.task import SimTask
from sim_eval.tasks import SimTaskName, get_task

log = logging.getLogger(__name__)
ARM_LABELS = tuple(SEG_ARM.values())  # the segmentation labels the frontend masks out


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95% Wilson score interval of a binomial proportion (z = 1.96)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z**2 / trials
    centre = (p + z**2 / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z**2 / (4 * trials**2)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


class Agent(Protocol):
    needs_frontend: bool

    def reset(self, env: RobotEnv) -> None: ...

    def plan(self, obs: RobotObservation, inputs: FrontendOutput | None) -> Chunk: ...


class OracleAgent:
    """The task's scripted oracle, fresh per episode."""

    needs_frontend = False

    def reset(self, env: RobotEnv) -> None:
        self.oracle = env.task.make_oracle()
        self.oracle.reset(env)

    def plan(self, obs: RobotObservation, inputs: FrontendOutput | None) -> Chunk:
        return self.oracle.plan(obs)


class TrainedAgent:
    """A trained run's policy behind the robot frontend (the zero-shot setting)."""

    needs_frontend = True

    def __init__(self, policy: object) -> None:
        self.policy = policy  # a tasks.policy.inference.Policy

    @classmethod
    def load(cls, run_dir: Path, torch_threads: int | None = None) -> TrainedAgent:
        """`torch_threads`: this process's intra-op threads (EvalParams.torch_threads)."""
        import torch  # only when a trained policy runs

        from tasks.policy.inference import Policy

        if torch_threads:
            torch.set_num_threads(torch_threads)
        return cls(Policy.load(run_dir))

    def reset(self, env: RobotEnv) -> None:
        pass

    def plan(self, obs: RobotObservation, inputs: FrontendOutput | None) -> Chunk:
        from tasks.policy.inference import Observation

        return self.policy.plan(
            Observation(inputs.image, inputs.ict, inputs.ict_mask, inputs.anchor_uv)
        )


class AgentSpec(BaseModel):
    """What to evaluate; picklable, so trials can run in worker processes."""

    kind: Literal["oracle", "trained"] = "oracle"
    run_dir: str | None = None

    def make(self, torch_threads: int | None = None) -> Agent:
        if self.kind == "oracle":
            return OracleAgent()
        if self.run_dir is None:
            raise HumanEgoError("a trained policy needs a run folder (--run ID)")
        return TrainedAgent.load(Path(self.run_dir), torch_threads)


class EvalParams(BaseModel):
    task: SimTaskName = DEFAULT_TASK
    condition: str = "nominal"
    trials: int = Field(40, ge=1)  # 40 trials per condition (appendix D.2)
    first_seed: int = 0
    workers: int = Field(1, ge=1)
    camera_every: int = Field(5, ge=1)  # MCAP camera frames at 2 Hz
    # Cycles per plan: 1 as in the paper (G.3); more lets a slow CPU policy finish trials, the
    # controller executing the stored trajectory in between.
    plan_every: int = Field(1, ge=1)
    controller: ControllerParams = Field(default_factory=ControllerParams)
    env: EnvParams = Field(default_factory=EnvParams)
    frontend: FrontendParams = Field(default_factory=FrontendParams)
    # Torch threads per trial process (None: torch's default, one per core). One: on 2 cores with
    # another process busy, torch's 2 threads made a cycle 1.6x slower (benchmarks/bench_eval.py).
    torch_threads: int | None = Field(1, ge=1)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.trials))


@dataclass
class TrialResult:
    seed: int
    success: bool
    failure_mode: str | None
    duration_s: float  # simulated
    cycles: int
    caged_cycles: int
    mp4: str
    mcap: str
    times_s: dict[str, float] = field(default_factory=dict)  # wall clock per loop part
    details: dict[str, float] = field(default_factory=dict)  # the check's (`Outcome.details`)


@dataclass
class EvaluationSummary:
    trials: list[TrialResult]
    successes: int
    success_rate: float
    ci: tuple[float, float]
    failures: dict[str, int]

    @classmethod
    def of(cls, trials: list[TrialResult], failure_modes: tuple[str, ...]) -> EvaluationSummary:
        """`failure_modes`: the task's (`SimTask.failure_modes`), each counted, zeros included."""
        k = sum(t.success for t in trials)
        counts = Counter(t.failure_mode for t in trials if not t.success)
        return cls(
            trials=trials,
            successes=k,
            success_rate=k / len(trials) if trials else 0.0,
            ci=wilson_interval(k, len(trials)),
            failures={mode: counts.get(mode, 0) for mode in failure_modes},
        )


class _Video:
    """An MP4 of the raw camera beside the policy image (PyAV, libx264)."""

    def __init__(self, path: Path, fps: float) -> None:
        import av

        self.container = av.open(str(path), mode="w")
        self.fps, self.stream = round(fps), None

    def add(self, frame: np.ndarray) -> None:
        import av

        if self.stream is None:
            self.stream = self.container.add_stream("libx264", rate=self.fps)
            self.stream.height, self.stream.width = frame.shape[:2]
            self.stream.pix_fmt = "yuv420p"
        for packet in self.stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
            self.container.mux(packet)

    def close(self) -> None:
        if self.stream is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
        self.container.close()


def _executed_action(chunk: Chunk, controller: ChunkController) -> np.ndarray:
    """(2, 10) the chunk step the controller executes this cycle: position, 6D, grasp."""
    k = int(controller._index[0])
    return np.concatenate(
        [
            np.asarray(chunk.positions)[k],
            rot6d_from_matrix(np.asarray(chunk.rotations)[k]),
            np.asarray(chunk.grasp)[k][:, None],
        ],
        axis=-1,
    )


def start_frontend(env: RobotEnv, params: FrontendParams | None = None) -> RobotFrontend:
    """The robot frontend of an episode just reset, its objects found by the ORACLE
    segmentation detector (simulation only) in the reset's scene capture, where the arms are
    at home and hide no object (`RobotEnv.reset`)."""
    robot, obs = env.robot, env.scene_observation
    frontend = RobotFrontend(env.task_spec, robot.K, robot.T_world_cam, params)
    prompts = {o.prompt: SEG_FIRST_OBJECT + i for i, o in enumerate(env.task_spec.objects)}
    oracle = OracleSegmentationDetector(obs.segmentation, prompts)
    arm_mask = frontend.arm_mask(obs.segmentation, ARM_LABELS)
    frontend.start(obs.rgb, obs.depth_m, arm_mask, oracle, oracle)
    return frontend


def frontend_step(frontend: RobotFrontend, obs: RobotObservation) -> FrontendOutput:
    """One cycle's policy inputs from an observation: the arm masked by its segmentation."""
    mask = frontend.arm_mask(obs.segmentation, ARM_LABELS)
    return frontend.step(obs.rgb, mask, obs.T_cam_ee, obs.gripper_opening, obs.gripper_closed)


def run_trial(
    env: RobotEnv, agent: Agent, seed: int, out_dir: Path, params: EvalParams
) -> TrialResult:
    """One seeded episode to its verdict, with its MP4 and MCAP written to `out_dir`."""
    times = {"frontend_s": 0.0, "policy_s": 0.0, "control_s": 0.0, "logging_s": 0.0}
    env.times.physics_s = env.times.render_s = 0.0
    env.segmentation = agent.needs_frontend
    obs = env.reset(seed)
    agent.reset(env)
    controller = ChunkController(params.controller)
    controller.reset(obs.T_cam_ee)
    frontend = None
    if agent.needs_frontend:
        start = time.perf_counter()
        frontend = start_frontend(env, params.frontend)
        times["frontend_s"] += time.perf_counter() - start
    out_dir.mkdir(parents=True, exist_ok=True)
    mp4, mcap = out_dir / f"trial-{seed:04d}.mp4", out_dir / f"trial-{seed:04d}.mcap"
    video = _Video(mp4, params.controller.control_hz)
    cycles = caged = 0
    with RolloutLog(mcap, env.robot, camera_every=params.camera_every) as rollout:
        done, info = False, {}
        while not done:
            start = time.perf_counter()
            inputs = None
            if frontend is not None:
                inputs = frontend_step(frontend, obs)
            t1 = time.perf_counter()
            if cycles % params.plan_every == 0:
                chunk = agent.plan(obs, inputs)
                t2 = time.perf_counter()
                targets = controller.update(chunk, obs.T_cam_ee)
            else:
                t2 = time.perf_counter()
                targets = controller.advance(obs.T_cam_ee)
            q = env.ik_targets(targets.T_ref_ee, targets.active)
            t3 = time.perf_counter()
            frame = obs.rgb if inputs is None else np.concatenate([obs.rgb, inputs.image], axis=1)
            video.add(frame)
            rollout.cycle(
                obs.time_s, obs.q, obs.gripper_opening, targets.T_ref_ee, targets.closed,
                targets.caged, _executed_action(chunk, controller), obs.rgb,
                env.ground_truth(obs),
            )  # fmt: skip
            t4 = time.perf_counter()
            obs, done, info = env.step(RobotCommand(q, targets.closed))
            times["frontend_s"] += t1 - start
            times["policy_s"] += t2 - t1
            times["control_s"] += t3 - t2
            times["logging_s"] += t4 - t3
            cycles += 1
            caged += int(targets.caged.any())
        outcome = info["outcome"]
        rollout.outcome(obs.time_s, outcome)
    video.close()
    times["physics_s"], times["render_s"] = env.times.physics_s, env.times.render_s
    return TrialResult(
        seed=seed,
        success=outcome.success,
        failure_mode=outcome.failure_mode,
        duration_s=outcome.time_s,
        cycles=cycles,
        caged_cycles=caged,
        mp4=str(mp4),
        mcap=str(mcap),
        times_s=times,
        details=outcome.details,
    )


def evaluation_task(params: EvalParams) -> SimTask:
    """The simulated task an evaluation runs; one error line for an unknown condition, a task
    without a simulation or a condition the task does not support."""
    get_condition(params.condition)
    task = get_task(params.task)
    task.check_condition(params.condition)
    return task


def make_env(params: EvalParams) -> RobotEnv:
    """The environment of an evaluation's task under its condition."""
    return RobotEnv(evaluation_task(params), get_condition(params.condition), params=params.env)


def _run_seeds(
    spec: AgentSpec, seeds: list[int], out_dir: Path, params: EvalParams
) -> list[TrialResult]:
    env = make_env(params)
    agent = spec.make(params.torch_threads)
    try:
        return [run_trial(env, agent, seed, out_dir, params) for seed in seeds]
    finally:
        env.close()


@contextmanager
def _callers_torch_threads(spec: AgentSpec) -> Iterator[None]:
    """Trials in this process set torch's process-wide thread count (`TrainedAgent.load`); put
    the caller's back afterwards, so that a training flow later in the same process (under
    `humanego serve`) does not train on the evaluation's one thread."""
    if spec.kind != "trained":
        yield
        return
    import torch

    before = torch.get_num_threads()
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_evaluation(
    spec: AgentSpec,
    params: EvalParams,
    out_dir: Path,
    on_trial: Callable[[TrialResult], None] | None = None,
) -> EvaluationSummary:
    """All trials of one evaluation; `workers` > 1 spreads seeds over processes."""
    task = evaluation_task(params)  # fail early on a bad name
    results: list[TrialResult] = []
    if params.workers == 1:
        env = make_env(params)
        try:
            with _callers_torch_threads(spec):
                agent = spec.make(params.torch_threads)
                for seed in params.seeds:
                    results.append(run_trial(env, agent, seed, out_dir, params))
                    log.info("trial %d: %s", seed, results[-1].failure_mode or "success")
                    if on_trial:
                        on_trial(results[-1])
        finally:
            env.close()
    else:
        with ProcessPoolExecutor(params.workers) as pool:
            futures = [pool.submit(_run_seeds, spec, [s], out_dir, params) for s in params.seeds]
            for future in futures:
                for result in future.result():
                    results.append(result)
                    if on_trial:
                        on_trial(result)
    return EvaluationSummary.of(sorted(results, key=lambda t: t.seed), task.failure_modes)
