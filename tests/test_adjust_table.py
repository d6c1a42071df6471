"""Adjust Table (issue 32) and the articulated parts it shares with Water Flowers (issue 31):
the crank's physics, the human's turn, the joints in the ground truth and the MCAP log, the
oracle, each named failure, and the controller through continuous rotation."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.geometry import make_T, rotation_angle
from sim_eval.articulation import hinge_angle
from sim_eval.controller import ChunkController, ControllerParams
from sim_eval.env import EnvParams, RobotEnv
from sim_eval.evaluate import AgentSpec, EvalParams, OracleAgent, run_evaluation, run_trial
from sim_eval.ground_truth import read_ground_truth, render_ground_truth
from sim_eval.mcap_log import read_log
from sim_eval.oracle import ScriptedChunk
from sim_eval.robot import build_robot_model
from sim_eval.scenes import SceneLayout
from sim_eval.synth import SynthParams, generate_episode
from sim_eval.tasks import adjust_table as at
from sim_eval.tasks import get_task

TASK = get_task("adjust_table")
TURN = 2 * np.pi


def _trial(tmp_path, oracle: dict | None = None, max_s: float | None = None, seed: int = 0):
    """One oracle trial of Adjust Table, perturbed through its oracle's parameters."""
    task = TASK
    if oracle is not None:
        params = at.OracleParams(**oracle)
        task = dataclasses.replace(TASK, make_oracle=lambda: at.AdjustTableOracle(params))
    env = RobotEnv(task, params=EnvParams(max_episode_s=max_s))
    try:
        return run_trial(env, OracleAgent(), seed, tmp_path, EvalParams(camera_every=50))
    finally:
        env.close()


def test_the_crank_stays_where_it_is_and_its_top_is_coupled_to_it():
    layout = TASK.sample_layout(np.random.default_rng(4), None)
    crank = layout.joint(at.CRANK)
    assert abs(np.rad2deg(crank.q0)) <= 10.0  # D.2: +-10 degrees around horizontal
    robot = build_robot_model(TASK, layout)
    model, d = robot.model, mujoco.MjData(robot.model)
    qc, ql = (model.joint(n).qposadr[0] for n in (at.CRANK, at.LIFT))
    assert d.qpos[qc] == pytest.approx(crank.q0)  # the layout's angle is the joint's
    mujoco.mj_step(model, d, int(1.0 / model.opt.timestep))
    assert abs(d.qpos[qc] - crank.q0) < np.deg2rad(1.0)  # friction holds it against gravity
    # Driven one revolution counter-clockwise, the top rises by the lead.
    dof = model.joint(at.CRANK).dofadr[0]
    for _ in range(int(4.0 / model.opt.timestep)):
        d.qfrc_applied[dof] = 2.0 * (crank.q0 + TURN - d.qpos[qc]) - 0.5 * d.qvel[dof]
        mujoco.mj_step(model, d)
    assert d.qpos[qc] - crank.q0 == pytest.approx(TURN, abs=0.05)
    assert d.qpos[ql] == pytest.approx(at.LEAD_M_PER_REV, abs=5e-4)


def test_a_layout_serialises_its_joints_only_when_it_has_some():
    layout = TASK.sample_layout(np.random.default_rng(0), None)
    dumped = layout.model_dump(mode="json")
    assert [j["name"] for j in dumped["joints"]] == [at.CRANK, at.LIFT]
    assert SceneLayout.model_validate(dumped) == layout
    bread = get_task("serve_bread").sample_layout(np.random.default_rng(0), None)
    assert "joints" not in bread.model_dump(mode="json")


def test_the_human_turns_the_crank_three_times_counter_clockwise_on_its_circle():
    layout = TASK.sample_layout(np.random.default_rng(2), None)
    demo = TASK.script(layout, np.random.default_rng(3), None)
    crank = layout.joint(at.CRANK)
    t = np.arange(0.0, demo.duration_s, 1 / 30)
    q = demo.joint_positions(t)
    held = demo.grasped(t)
    assert not held[0] and not held[-1]  # approaches, grasps, releases, withdraws
    turned = (q[at.CRANK][-1] - crank.q0) / TURN
    assert 3.0 <= turned < 3.1
    assert (np.diff(q[at.CRANK]) > -0.02).all()  # counter-clockwise throughout, but for tremor
    np.testing.assert_allclose(q[at.LIFT], (q[at.CRANK] - crank.q0) / TURN * at.LEAD_M_PER_REV)
    # The handle follows the hand: the pinch point stays on the crank's circle, at the
    # handle's angle, and the handle body is where the crank puts it.
    pinch = demo.pinch_pose(t[held])[0][:, :3, 3]
    hub = np.asarray(crank.anchor_world)
    radius = np.linalg.norm((pinch - hub)[:, [0, 2]], axis=1)
    assert np.abs(radius - at.CRANK_RADIUS_M).max() < 0.003
    angle = hinge_angle(crank, pinch) + np.arctan2(*(pinch[0] - hub)[[2, 0]])
    assert np.abs(angle - q[at.CRANK][held]).max() < np.deg2rad(3.0)
    handle = demo.object_poses(t)[at.HANDLE][held]
    depth = at.ARM_THICKNESS_M / 2 + at.HANDLE_LENGTH_M / 2
    np.testing.assert_allclose(
        handle[:, :3, 3], at.handle_point(hub, q[at.CRANK][held], depth), atol=1e-9
    )
    # Speed changes within a turn, a slow hand (E.2's 0.15 m/s), a wrist that adjusts a little.
    turning = held & (q[at.CRANK] - crank.q0 > 0.5) & (q[at.CRANK][-1] - q[at.CRANK] > 0.5)
    omega = np.gradient(q[at.CRANK], t)[turning]
    assert omega.max() / omega.min() > 1.15
    speed = np.linalg.norm(np.gradient(demo.pinch_pose(t)[0][:, :3, 3], t, axis=0), axis=1)
    assert speed[held].max() < 0.15
    R = demo.pinch_pose(t[turning])[0][:, :3, :3]
    wobble = np.rad2deg(rotation_angle(R[0], R))
    assert 1.0 < wobble.max() < 15.0


def test_the_synthetic_ground_truth_records_the_joints_and_renders_them(tmp_path):
    out = generate_episode("adjust_table", 5, tmp_path / "up", SynthParams(fps=10, render_size=128))
    gt = read_ground_truth(out)
    assert [j.name for j in gt.layout.joints] == [at.CRANK, at.LIFT]
    ((joint, start_ns, end_ns),) = gt.scene["drive_ns"]
    assert joint == at.CRANK and gt.scene["grasp_ns"] == [start_ns, end_ns]
    q, lift = gt.array(f"{at.CRANK}_q"), gt.array(f"{at.LIFT}_q")
    assert (q[-1] - q[0]) / TURN > 3.0 and lift[-1] == pytest.approx(3 * at.LEAD_M_PER_REV, 0.05)
    # The handle's segment moves with the recorded crank angle.
    first, last = 0, len(q) - 1
    seg = render_ground_truth(out, [first, last]).segmentation
    assert (seg == gt.segment_ids[at.HANDLE]).any(axis=(1, 2)).all()


@pytest.fixture(scope="module")
def oracle_trial(tmp_path_factory):
    params = EvalParams(task="adjust_table", trials=1, camera_every=50)
    return run_evaluation(AgentSpec(), params, tmp_path_factory.mktemp("oracle")).trials[0]


def test_the_scripted_oracle_turns_three_revolutions(oracle_trial):
    assert oracle_trial.success, oracle_trial.failure_mode
    assert 3.0 <= oracle_trial.details["revolutions"] < 3.1


def test_the_mcap_log_carries_the_joints_and_the_revolutions(oracle_trial):
    log = read_log(oracle_trial.mcap)
    joints = log["/ground_truth/joints"]
    assert len(joints) == oracle_trial.cycles
    assert joints[0][1]["name"] == [at.CRANK, at.LIFT]
    turned = (joints[-1][1]["position"][0] - joints[0][1]["position"][0]) / TURN
    assert turned > 2.9
    assert log["/outcome/details"][0][1]["details"] == oracle_trial.details
    assert log["/outcome"][0][1] == {"success": True, "failure_mode": None,
                                     "time_s": oracle_trial.duration_s}  # fmt: skip


def test_a_scene_without_joints_logs_none():
    env = RobotEnv(get_task("serve_bread"))
    try:
        obs = env.reset(0)
        assert env.joint_positions() == {} and "joint_positions" not in env.ground_truth(obs)
    finally:
        env.close()


def test_failure_a_the_handle_never_grasped(tmp_path):
    trial = _trial(tmp_path, max_s=2.0)  # out of time before the fingers reach it
    assert trial.failure_mode == "handle_never_grasped"


def test_failure_b_a_slipping_grasp_records_the_revolutions_at_the_slip(tmp_path):
    # A yank a whole radian ahead on the circle pulls the handle out of the fingers.
    trial = _trial(tmp_path, oracle={"turn_lead_rad": 1.0, "turn_radps": 6.0})
    assert trial.failure_mode == "slipped" and trial.details["revolutions"] < 0.25
    # Letting go after one and a half turns is a slip too, counted where it happened.
    trial = _trial(tmp_path, oracle={"revolutions": 1.5})
    assert trial.failure_mode == "slipped"
    assert trial.details["revolutions"] == pytest.approx(1.5, abs=0.05)


def test_failure_c_turned_the_wrong_way(tmp_path):
    trial = _trial(tmp_path, oracle={"direction": -1.0})
    assert trial.failure_mode == "wrong_direction" and trial.details["revolutions"] < -0.25


def test_the_check_forgives_a_flicker_and_times_out_while_held():
    check = at.AdjustTableCheck()

    def update(t: float, turns: float, holding: bool):
        return check.update(at.CrankSnapshot(t, 0.3 + turns * TURN, holding))

    assert update(0.0, 0.0, False) is None  # not yet grasped: no slip
    assert update(0.1, 0.0, True) is None
    assert update(0.2, 1.0, False) is None and update(0.3, 1.1, False) is None  # 2 cycles
    assert update(0.4, 1.2, True) is None  # held again: not a slip
    outcome = check.finish()
    assert (outcome.failure_mode, outcome.details["revolutions"]) == ("timeout", 1.2)
    assert update(0.5, 3.0, True).success


def test_the_controller_turns_a_gripper_through_revolutions_without_wrapping_back():
    """Chunks that spin the EE about its fingers for three turns, under our cage at 0.1 rad
    per cycle and under the paper's 0.02 rad at 0.015: the EMA/SLERP target follows every
    cycle the same way round. (Spun faster than its cage allows, the target lags further
    every cycle, and once it lags half a turn SLERP takes the short way back: a plan must not
    outrun the cage. Adjust Table's gripper does not turn: the handle's sleeve spins.)"""
    for cage, rate in ((ControllerParams().max_step_rad, 0.1), (0.02, 0.015)):
        controller = ChunkController(ControllerParams(max_step_rad=cage))
        T0 = np.stack([np.eye(4), make_T(np.eye(3), np.array([0.0, 0.0, 0.5]))])
        controller.reset(T0)
        spin = np.array([0.0, 1.0, 0.0])
        steps, angle, targets = 50, 0.0, []
        for _cycle in range(int(3 * TURN / rate)):
            angle += rate
            k = angle + rate / 2 * (np.arange(steps) - 25)
            R = np.repeat(np.eye(3)[None, None], steps, axis=0).repeat(2, axis=1)
            R[:, 1] = Rotation.from_rotvec(k[:, None] * spin).as_matrix()
            chunk = ScriptedChunk(
                np.zeros((steps, 2, 3)) + T0[:, :3, 3], R, np.zeros((steps, 2)),
                np.array([False, True]),
            )  # fmt: skip
            targets.append(controller.update(chunk, T0).T_ref_ee[1, :3, :3])
        R_t = np.stack(targets)
        step = Rotation.from_matrix(np.einsum("kji,kjl->kil", R_t[:-1], R_t[1:])).as_rotvec()
        assert (step @ spin > 0).all()  # never the short way back at a wrap
        assert np.linalg.norm(step, axis=1).max() <= cage + 1e-9
        turned = np.sum(np.linalg.norm(step, axis=1))
        assert turned == pytest.approx(3 * TURN, abs=0.3)
