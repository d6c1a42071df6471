"""Downstack Cups (issue 30 items 2-4): the cups' physics, the oracle, each named failure, the
push rule and the active anchor."""

from __future__ import annotations

import dataclasses
from functools import partial

import mujoco
import numpy as np
import pytest

from schemas.geometry import make_T
from schemas.task_specs import DOWNSTACK_CUPS, SERVE_BREAD
from sim_eval.controller import ChunkController, ControllerParams
from sim_eval.env import EnvParams, RobotCommand, RobotEnv
from sim_eval.evaluate import (
    AgentSpec,
    EvalParams,
    OracleAgent,
    frontend_step,
    run_evaluation,
    run_trial,
    start_frontend,
)
from sim_eval.robot import build_robot_model
from sim_eval.tasks import downstack_cups as dc
from sim_eval.tasks import get_task
from tasks.anchor import active_anchors
from tasks.latching import NO_HOLDER, LatchParams, latch_objects

TASK = get_task("downstack_cups")
LIGHT, WHITE, DARK = (DOWNSTACK_CUPS.object_index(n) for n in (dc.LIGHT, dc.WHITE, dc.DARK))


def _trial(tmp_path, task=TASK, oracle: dict | None = None, max_s: float | None = None):
    """One oracle trial (seed 0) of `task`, perturbed through its oracle's parameters."""
    if oracle is not None:
        params = dc.OracleParams(**oracle)
        task = dataclasses.replace(task, make_oracle=lambda: dc.DownstackOracle(params))
    env = RobotEnv(task, params=EnvParams(max_episode_s=max_s))
    try:
        return run_trial(env, OracleAgent(), 0, tmp_path, EvalParams(camera_every=50))
    finally:
        env.close()


def test_the_cups_stand_stacked_at_rest():
    layout = TASK.sample_layout(np.random.default_rng(3), None)
    robot = build_robot_model(TASK, layout)
    d = mujoco.MjData(robot.model)
    mujoco.mj_forward(robot.model, d)
    start = {o.name: d.xpos[robot.model.body(o.name).id].copy() for o in layout.objects}
    mujoco.mj_step(robot.model, d, int(1.0 / robot.model.opt.timestep))
    for name, p0 in start.items():  # a second later: where they were put, upright
        body = robot.model.body(name).id
        assert np.linalg.norm(d.xpos[body] - p0) < 0.002, name
        assert d.xmat[body].reshape(3, 3)[2, 2] > 0.999, name


@pytest.mark.parametrize("seed", [0, 7])
def test_the_scripted_oracle_builds_the_tower(tmp_path, seed):
    params = EvalParams(task="downstack_cups", trials=1, first_seed=seed, camera_every=50)
    trial = run_evaluation(AgentSpec(), params, tmp_path).trials[0]
    assert trial.success, trial.failure_mode


def test_failure_a_the_light_blue_cup_never_touched(tmp_path):
    # Out of time before the fingers reach the cup.
    assert _trial(tmp_path, max_s=2.0).failure_mode == "light_blue_never_contacted"


def test_failure_b_pushed_but_not_onto_the_dark_blue_cup(tmp_path):
    # The dark-blue cup 12 cm away: the push drops the light-blue cup into the gap.
    far = partial(dc.sample_layout, params=dc.DownstackRandomisation(gap_m=(0.12, 0.12)))
    task = dataclasses.replace(TASK, sample_layout=far)
    assert _trial(tmp_path, task, max_s=25.0).failure_mode == "toppled_off_target"


def test_failure_c_the_white_cup_never_grasped(tmp_path):
    # The fingers close 4 cm above the white cup.
    trial = _trial(tmp_path, oracle={"grasp_below_top_m": -0.04}, max_s=30.0)
    assert trial.failure_mode == "white_not_grasped"


def test_failure_d_the_white_cup_not_placed(tmp_path):
    # Let go 8 cm above the light-blue rim: the white cup falls off or lands tipped.
    trial = _trial(tmp_path, oracle={"place_clearance_m": 0.08}, max_s=30.0)
    assert trial.failure_mode == "white_not_placed"


def _pose(x: float, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    return make_T(np.eye(3), np.array([x, y, z]))


def test_the_push_rule_slides_a_pushed_object_with_the_gripper_until_it_moves_off():
    n = 50
    objects = np.stack([_pose(0.0), _pose(0.3), _pose(-0.3)])
    # The right gripper comes from the right at the cups' height, 1 cm to one side of the
    # object's axis, sweeps 15 cm left, then backs off 5 cm to the right.
    xs = np.concatenate([np.linspace(0.10, -0.05, n), np.linspace(-0.05, 0.0, 10)])
    T_right = np.stack([_pose(x, 0.01) for x in xs])
    n = len(xs)
    T_hand = np.stack([np.tile(_pose(5, 5, 5), (n, 1, 1)), T_right], axis=1)
    closed = np.zeros((n, 2), bool)
    closed[:, 1] = True  # closed far away: no grasp
    r = LatchParams().push_radius_m
    pushed = latch_objects(T_hand, closed, np.ones((n, 2), bool), objects, pushed=[0])
    assert (pushed.holder == NO_HOLDER).all()
    # It moved with the gripper from the contact (one disc radius away) to the sweep's end and
    # stayed there when the gripper backed off; height and side offset kept.
    step = xs[0] - xs[1]
    end = pushed.T_ref_objects[-1, 0, :3, 3]
    assert abs(end[0] - (-0.05 - np.sqrt(r**2 - 0.01**2))) < step
    np.testing.assert_allclose(end[1:], [0.0, 0.0])
    np.testing.assert_allclose(
        pushed.T_ref_objects[:, 1:], np.broadcast_to(objects[1:], (n, 2, 4, 4))
    )
    # Not declared pushed: the same sweep leaves it where it was.
    still = latch_objects(T_hand, closed, np.ones((n, 2), bool), objects)
    np.testing.assert_allclose(still.T_ref_objects[-1, 0], objects[0])


def test_the_active_anchor_moves_on_after_the_push_and_stays_for_a_single_step_task():
    n = 60
    T = np.tile(np.stack([_pose(0.0), _pose(0.1), _pose(-0.1)]), (n, 1, 1, 1))
    holder = np.full((n, 3), NO_HOLDER, np.int8)
    T[10:20, LIGHT, 0, 3] = np.linspace(0.0, -0.08, 10)  # pushed 8 cm ...
    T[20:, LIGHT, 0, 3] = -0.08  # ... then still
    holder[30:45, WHITE] = 1  # the white cup held, then released
    anchors = active_anchors(DOWNSTACK_CUPS, T, holder)
    assert (anchors[:20] == LIGHT).all()  # during the push: the light-blue cup
    assert (anchors[21:] == WHITE).all()  # from the frame it stops: the white cup, to the end
    # Serve Bread's one anchor stays the croissant through a grasp and a release.
    sb = np.tile(np.stack([_pose(0.0), _pose(0.2)]), (n, 1, 1, 1))
    sb_holder = np.full((n, 2), NO_HOLDER, np.int8)
    sb_holder[10:30, 0] = 1
    assert (active_anchors(SERVE_BREAD, sb, sb_holder) == 0).all()


def test_the_robot_frontend_switches_the_anchor_when_the_oracle_pushes():
    """The frontend's active anchor: the light-blue cup through the push, then the white one."""
    env = RobotEnv(TASK)
    obs = env.reset(0)
    oracle = TASK.make_oracle()
    oracle.reset(env)
    frontend = start_frontend(env)
    controller = ChunkController(ControllerParams())
    controller.reset(obs.T_cam_ee)
    seen = []
    while obs.time_s < 15.0 and oracle.phase != "down":
        frontend_step(frontend, obs)
        seen.append((oracle.phase, frontend.active_anchor.index))
        targets = controller.update(oracle.plan(obs), obs.T_cam_ee)
        q = env.ik_targets(targets.T_ref_ee, targets.active)
        obs, _, _ = env.step(RobotCommand(q, targets.closed))
    env.close()
    assert all(a == LIGHT for phase, a in seen if phase in ("above_push", "beside", "push"))
    assert seen[-1] == ("above", WHITE)


def test_the_deployment_forms_offer_every_registered_task():
    from prefect.utilities.callables import parameter_schema

    from flows.evaluate import evaluate
    from flows.preprocess import preprocess
    from flows.retrain import retrain_and_evaluate

    tasks = {"serve_bread", "downstack_cups", "adjust_table", "water_flowers"}
    schema = parameter_schema(retrain_and_evaluate.fn).model_dump()
    assert tasks <= set(schema["properties"]["task"]["enum"])
    # Preprocessing lists them but takes a lab's declared task too (no enum to enforce).
    task = parameter_schema(preprocess.fn).model_dump()["properties"]["task"]
    assert tasks <= set(task["examples"]) and "enum" not in task
    schema = parameter_schema(evaluate.fn).model_dump()
    task = schema["definitions"]["EvalParams"]["properties"]["task"]
    assert tasks <= set(task["enum"])
