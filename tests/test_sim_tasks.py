"""Tasks as plug-ins (issue 30): a task is one `SimTask`, found by name; a new one needs no
change to any other module."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from typer.testing import CliRunner

import schemas.task_specs
import sim_eval.tasks
from flows.cli import app
from schemas.constants import HANDS
from schemas.errors import HumanEgoError, UnknownTaskError
from schemas.task_specs import (
    AppearanceHint,
    ObjectSpec,
    TaskSpec,
    get_task_spec,
    register_task_spec,
)
from sim_eval.env import EnvParams
from sim_eval.evaluate import AgentSpec, EvalParams, run_evaluation
from sim_eval.oracle import OracleMotion, ScriptedChunk, chunk_towards
from sim_eval.scenes import TABLE_SIZE_XY, ObjectLayout, SceneLayout, pose_on_table, quat_wxyz
from sim_eval.success import Outcome
from sim_eval.task import SimTask
from sim_eval.tasks import get_task, register_task, task_names

BOX = TaskSpec(
    name="poke_box",
    description="A red box to stay away from.",
    objects=[
        ObjectSpec(
            name="box",
            prompt="red box",
            appearance=AppearanceHint(hsv_low=(0, 150, 80), hsv_high=(6, 255, 255)),
        )
    ],
    anchor="box",
    arms=["right"],
    scene="poke_box",
    max_episode_s=0.5,
)


def _layout(rng: np.random.Generator, condition=None) -> SceneLayout:
    table_h = float(rng.uniform(0.7, 0.8))
    box = ObjectLayout(
        name="box", T_world_object=pose_on_table(0.1, 0.3, table_h + 0.03, 0.0), size_m=(0.06,) * 3
    )
    return SceneLayout(
        task=BOX.name, table_height_m=table_h, table_center_xy=(0.0, TABLE_SIZE_XY[1] / 2),
        objects=[box],
    )  # fmt: skip


def _add_box(spec: mujoco.MjSpec, layout: SceneLayout) -> None:
    obj = layout.object("box")
    body = spec.worldbody.add_body(name="box", pos=obj.T[:3, 3], quat=quat_wxyz(obj.T))
    body.add_freejoint(name="box_joint")
    body.add_geom(
        name="box_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03] * 3, rgba=[0.8, 0.1, 0.1, 1]
    )


class _StayOracle:
    """Holds the arm where it starts."""

    phase, closing = "stay", False

    def reset(self, env) -> None:
        self.env, self.side = env, HANDS.index("right")

    def plan(self, obs) -> ScriptedChunk:
        T = self.env.robot.T_world_cam @ obs.T_cam_ee[self.side]
        return chunk_towards(
            obs, self.env.robot.T_world_cam, self.side, T, T, False, OracleMotion()
        )


class _UntouchedCheck:
    """Decides nothing early: `left_alone` at the time limit."""

    def step(self, env) -> Outcome | None:
        self.time_s = float(env.data.time)
        return None

    def finish(self) -> Outcome:
        return Outcome(False, "left_alone", self.time_s)


POKE_BOX = SimTask(
    spec=BOX,
    sample_layout=_layout,
    add_objects=_add_box,
    add_grasp_proxies=lambda spec, layout: None,
    script=lambda layout, rng, params: pytest.fail("no human script in this test"),
    make_oracle=_StayOracle,
    make_check=_UntouchedCheck,
    failure_modes=("box_moved", "left_alone"),
    conditions=("nominal",),
)


@pytest.fixture
def poke_box(monkeypatch: pytest.MonkeyPatch) -> SimTask:
    """The fake task registered for one test only."""
    monkeypatch.setattr(sim_eval.tasks, "_TASKS", dict(sim_eval.tasks._TASKS))
    monkeypatch.setattr(schemas.task_specs, "_TASK_SPECS", dict(schemas.task_specs._TASK_SPECS))
    return register_task(POKE_BOX)


def test_serve_bread_is_registered_with_its_spec() -> None:
    task = get_task("serve_bread")
    assert task.spec is get_task_spec("serve_bread")
    assert "off_plate" in task.failure_modes and "novel_object" in task.conditions


def test_a_registered_task_is_found_by_name_here_and_by_preprocessing(poke_box) -> None:
    assert get_task("poke_box") is poke_box
    assert get_task_spec("poke_box") is BOX  # what ingest and preprocessing look up
    assert task_names() == [
        "adjust_table", "downstack_cups", "poke_box", "serve_bread", "water_flowers"
    ]  # fmt: skip


def test_an_unknown_task_is_one_line_naming_the_known_ones(poke_box) -> None:
    with pytest.raises(UnknownTaskError) as error:
        get_task("serve_bred")
    assert str(error.value) == (
        "unknown task 'serve_bred': expected one of adjust_table, downstack_cups, poke_box,"
        " serve_bread, water_flowers"
    )
    result = CliRunner().invoke(app, ["evaluate", "--policy", "oracle", "--task", "serve_bred"])
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        "error: unknown task 'serve_bred': expected one of adjust_table, downstack_cups,"
        " poke_box, serve_bread, water_flowers"
    ]


def test_a_task_with_a_spec_but_no_simulation_says_so_in_one_line(poke_box) -> None:
    register_task_spec(BOX.model_copy(update={"name": "lab_task"}))
    with pytest.raises(UnknownTaskError, match=r"^task 'lab_task' has no simulation: simulated "):
        get_task("lab_task")


def test_a_condition_the_task_does_not_vary_is_refused(poke_box) -> None:
    with pytest.raises(HumanEgoError, match="'poke_box' does not support condition 'lighting'"):
        run_evaluation(AgentSpec(), EvalParams(task="poke_box", condition="lighting"), None)


def test_the_generic_evaluation_runs_a_new_task_with_its_oracle_and_check(poke_box, tmp_path):
    params = EvalParams(task="poke_box", trials=1, env=EnvParams(settle_s=0.0))
    summary = run_evaluation(AgentSpec(kind="oracle"), params, tmp_path)
    (trial,) = summary.trials
    assert (trial.success, trial.failure_mode, trial.cycles) == (False, "left_alone", 5)
    assert summary.failures == {"box_moved": 0, "left_alone": 1}
