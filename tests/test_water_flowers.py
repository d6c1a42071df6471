"""Water Flowers (issue 31): the faucet's articulated parts, the two-handed human with D.2's
strict ordering, both hands in the MPS files, the bimanual oracle through the controller, and
each named failure of the success check, the ordering failure among them."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from schemas.constants import INDEX_TIP, THUMB_TIP, WRIST
from schemas.geometry import make_T
from sim_eval.articulation import detent_force
from sim_eval.controller import ChunkController
from sim_eval.env import EnvParams, RobotCommand, RobotEnv
from sim_eval.evaluate import AgentSpec, EvalParams, OracleAgent, run_evaluation, run_trial
from sim_eval.ground_truth import read_ground_truth
from sim_eval.mcap_log import read_log
from sim_eval.oracle import ScriptedChunk
from sim_eval.robot import build_robot_model
from sim_eval.scenes import SceneLayout
from sim_eval.synth import SynthParams, generate_episode
from sim_eval.tasks import get_task
from sim_eval.tasks import water_flowers as wf
from tasks.recordings import open_recording
from tasks.recordings.validate import validate_recording

TASK = get_task("water_flowers")


def _trial(tmp_path, oracle: dict | None = None, max_s: float | None = None, seed: int = 0):
    """One oracle trial of Water Flowers, perturbed through its oracle's parameters."""
    task = TASK
    if oracle is not None:
        params = wf.OracleParams(**oracle)
        task = dataclasses.replace(TASK, make_oracle=lambda: wf.WaterFlowersOracle(params))
    env = RobotEnv(task, params=EnvParams(max_episode_s=max_s))
    try:
        return run_trial(env, OracleAgent(), seed, tmp_path, EvalParams(camera_every=50))
    finally:
        env.close()


def test_layouts_place_the_pot_at_three_places_and_turn_the_faucet_within_15_degrees():
    places, swivels = set(), []
    for seed in range(40):
        layout = TASK.sample_layout(np.random.default_rng(seed), None)
        offset = layout.object(wf.POT).T[:2, 3] - wf.sink_centre(layout)[:2]
        near = [k for k, xy in wf.POT_PLACES.items() if np.abs(offset - xy).max() <= 0.01]
        places |= set(near)
        swivels.append(np.rad2deg(layout.joint(wf.SWIVEL).q0))
        socket = np.asarray(wf.faucet(layout).socket)
        head = layout.object(wf.HEAD).T[:3, 3]
        assert np.linalg.norm(socket[:2] - head[:2]) < 1e-9  # the head hangs in the socket
    assert places == set(wf.POT_PLACES)
    assert -15.0 <= min(swivels) < -5.0 and 5.0 < max(swivels) <= 15.0
    dumped = layout.model_dump(mode="json")
    assert SceneLayout.model_validate(dumped) == layout
    valve = next(j for j in dumped["joints"] if j["name"] == wf.VALVE)
    assert valve["detents"] == list(wf.VALVE_DETENTS_RAD)
    # A joint without detents writes what it wrote before they existed.
    crank = get_task("adjust_table").sample_layout(np.random.default_rng(0), None)
    assert not {"detents", "detent_force", "detent_width"} & set(
        crank.model_dump(mode="json")["joints"][0]
    )


def test_a_detent_pulls_towards_itself_within_its_width_only():
    valve = TASK.sample_layout(np.random.default_rng(0), None).joint(wf.VALVE)
    open_rad, width = wf.VALVE_DETENTS_RAD[1], valve.detent_width
    assert detent_force(valve, open_rad) == pytest.approx(0.0, abs=1e-6)  # the other: a tail
    assert detent_force(valve, open_rad - width) == pytest.approx(valve.detent_force, rel=1e-4)
    assert detent_force(valve, open_rad + width) == pytest.approx(-valve.detent_force, rel=1e-4)
    assert abs(detent_force(valve, 0.25)) < 0.01 * valve.detent_force  # between the two


def test_the_faucet_holds_still_the_head_springs_back_and_the_valve_clicks_open():
    env = RobotEnv(TASK)
    env.segmentation = False
    try:
        obs = env.reset(1)
        layout = env.robot.layout
        model, d = env.model, env.data
        q0 = env.joint_positions()
        assert q0[wf.SWIVEL] == pytest.approx(layout.joint(wf.SWIVEL).q0, abs=1e-3)
        assert abs(q0[wf.PULL]) < 1e-3 and abs(q0[wf.VALVE]) < 1e-3
        pull, valve = (model.joint(n) for n in (wf.PULL, wf.VALVE))
        d.qpos[pull.qposadr[0]] = 0.14  # pulled out and let go
        d.qpos[valve.qposadr[0]] = 0.40  # flicked most of the way
        mujoco.mj_forward(model, d)
        hold = RobotCommand(obs.q, np.zeros(2, dtype=bool))
        for _ in range(15):
            env.step(hold)
        q = env.joint_positions()
        assert q[wf.PULL] < 0.01  # the return spring pulls it back into the socket
        assert q[wf.VALVE] == pytest.approx(wf.VALVE_DETENTS_RAD[1], abs=0.03)  # clicked open
        assert q[wf.SWIVEL] == pytest.approx(q0[wf.SWIVEL], abs=1e-3)
    finally:
        env.close()


@pytest.fixture(scope="module")
def demo():
    layout = TASK.sample_layout(np.random.default_rng(2), None)
    return TASK.script(layout, np.random.default_rng(3), None)


def test_the_human_holds_the_nozzle_over_the_pot_before_the_right_hand_opens_the_valve(demo):
    layout, left = demo.layout, demo.left
    t = np.arange(0.0, demo.duration_s, 1 / 30)
    q = demo.joint_positions(t)
    head = demo.object_poses(t)[wf.HEAD]
    nozzle = head[:, :3, :3] @ wf.NOZZLE_LOCAL + head[:, :3, 3]
    rim = wf._nozzle_target(layout, 0.0)
    over = (np.linalg.norm(nozzle[:, :2] - rim[:2], axis=1) < 0.015) & (
        np.abs(nozzle[:, 2] - rim[2] - 0.04) <= 0.01
    )
    opened = q[wf.VALVE] >= wf.VALVE_OPEN_RAD
    assert over.any() and opened.any()
    # Strict ordering: the left holds the head and the nozzle is over the pot before the right
    # takes the handle; the valve opens while the nozzle is there; the right lets go first.
    assert left.t_attach_s < t[over][0] < demo.t_attach_s < t[opened][0]
    assert over[opened & (t < demo.t_detach_s)].all()
    assert demo.t_detach_s < left.t_detach_s
    assert 0.12 < q[wf.PULL].max() < 0.16  # D.2: about 15 cm out of the socket
    tip_travel = 2 * wf.LEVER_LENGTH_M * np.sin(q[wf.VALVE].max() / 2)
    assert 0.03 <= tip_travel <= 0.05  # D.2: 3-5 cm to the right
    assert abs(q[wf.PULL][-1]) < 0.01  # guided back into its socket
    # The right waits visibly at its pre-grasp, fingers open, while the left works.
    right_pinch, right_opening = demo.pinch_pose(t)
    lever = wf._lever_point(layout, 0.0, 0.07)
    waiting = (t > t[over][0] - 1.0) & (t < t[over][0] + 0.4)
    assert waiting.sum() > 5
    assert (np.linalg.norm(right_pinch[waiting, :3, 3] - lever, axis=1) < 0.15).all()
    assert (right_opening[waiting] > 0.9).all()


def test_the_left_hand_is_the_mirrored_model_in_aria_order_at_its_pinch(demo):
    t = np.linspace(demo.left.t_attach_s, demo.left.t_detach_s, 20)
    lm, elbow, shoulder = demo.left.hand(t)
    T_pinch, _ = demo.left.pinch_pose(t)
    np.testing.assert_allclose((lm[:, THUMB_TIP] + lm[:, INDEX_TIP]) / 2, T_pinch[:, :3, 3],
                               atol=1e-9)  # fmt: skip
    right_shoulder = demo.hand(t)[2]
    assert (shoulder[:, 0] < right_shoulder[:, 0] - 0.3).all()  # the left side of the body
    assert (elbow[:, 0] < lm[:, WRIST, 0]).all()  # the elbow out to the left
    # Pinching the head from the front, the left thumb is on its right, the index on its left.
    assert (lm[:, THUMB_TIP, 0] > lm[:, INDEX_TIP, 0]).all()


def test_both_hands_are_written_as_mps_tracking_that_validation_accepts(tmp_path):
    out = generate_episode("water_flowers", 5, tmp_path / "up", SynthParams(fps=10, render_size=96))
    summary = validate_recording(out, "water_flowers")
    assert summary.task == "water_flowers"
    gt = read_ground_truth(out)
    assert gt.array("left_grasp").any() and gt.array("right_grasp").any()
    assert set(gt.scene) >= {"left_grasp_ns", "grasp_ns", "drive_ns"}
    recording = open_recording(out)
    hands = recording.hands(recording.frame_timestamps_ns)
    for h, side in enumerate(("left", "right")):
        truth = gt.array(f"{side}_landmarks_world").reshape(-1, 21, 3)
        ok = hands.valid[:, h] & np.isfinite(truth).all(axis=(1, 2))
        assert ok.mean() > 0.6
        error = np.linalg.norm(hands.landmarks_world[ok, h] - truth[ok], axis=-1)
        assert np.median(error) < 0.01  # today's noise model: millimetres, not a swap of hands


@pytest.fixture(scope="module")
def oracle_trial(tmp_path_factory):
    params = EvalParams(task="water_flowers", trials=1, camera_every=50)
    return run_evaluation(AgentSpec(), params, tmp_path_factory.mktemp("oracle")).trials[0]


def test_the_scripted_oracle_waters_the_flowers_with_both_arms(oracle_trial):
    assert oracle_trial.success, oracle_trial.failure_mode
    d = oracle_trial.details
    assert 0.03 <= d["nozzle_height_m"] <= 0.05 and d["nozzle_off_axis_m"] < 0.01
    assert np.rad2deg(wf.VALVE_OPEN_RAD) < d["valve_deg"] and d["pull_m"] > 0.12
    log = read_log(oracle_trial.mcap)
    names = log["/ground_truth/joints"][0][1]["name"]
    assert names == [wf.SWIVEL, *wf.HEAD_JOINTS, wf.VALVE]


def test_failure_left_a_the_head_never_grasped(tmp_path):
    assert _trial(tmp_path, max_s=1.5).failure_mode == "left_head_not_pulled"


def test_failure_left_b_the_head_slips_when_carried_past_its_hose(tmp_path):
    trial = _trial(tmp_path, oracle={"pot_offset_m": (0.0, -0.3)})
    assert trial.failure_mode == "left_head_slipped"


def test_failure_left_c_the_nozzle_held_beside_the_pot(tmp_path):
    # The right waits for a nozzle over the pot, which never comes: the left's miss it is.
    trial = _trial(tmp_path, oracle={"pot_offset_m": (0.06, 0.0)}, max_s=15.0)
    assert trial.failure_mode == "left_not_above_pot"


def test_failure_left_c_the_head_held_tilted(tmp_path):
    trial = _trial(tmp_path, oracle={"head_tilt_deg": 30.0}, max_s=15.0)
    assert trial.failure_mode == "left_not_above_pot"
    assert trial.details["nozzle_tilt_deg"] > 20.0


def test_failure_right_a_the_handle_never_grasped(tmp_path):
    trial = _trial(tmp_path, oracle={"lever_grasp_m": 0.13}, max_s=15.0)  # beyond its tip
    assert trial.failure_mode == "right_handle_not_grasped"


def test_failure_right_b_the_handle_not_flicked_far_enough(tmp_path):
    trial = _trial(tmp_path, oracle={"flick_rad": 0.2}, max_s=15.0)
    assert trial.failure_mode == "right_valve_not_opened"
    assert trial.details["valve_deg"] < np.rad2deg(wf.VALVE_OPEN_RAD)


def test_failure_ordering_the_valve_opened_before_the_nozzle_was_over_the_pot(tmp_path):
    # The right does not wait, and the left pulls slowly: the valve opens mid-pull.
    trial = _trial(tmp_path, oracle={"wait_for_left": False, "pull_motion": {"speed_mps": 0.03}})
    assert trial.failure_mode == "valve_opened_early"


def _snapshot(t: float, **kw) -> wf.WaterSnapshot:
    over = {"left_holding": True, "right_holding": True, "pull_m": 0.14,
            "nozzle_off_axis_m": 0.005, "nozzle_height_m": 0.04, "nozzle_tilt_rad": 0.05,
            "valve_rad": 0.5}  # fmt: skip
    return wf.WaterSnapshot(time_s=t, **{**over, **kw})


def test_the_check_needs_two_seconds_over_the_pot_with_the_valve_open():
    check = wf.WaterFlowersCheck()
    assert check.update(_snapshot(0.0, valve_rad=0.0)) is None
    assert check.update(_snapshot(0.1)) is None
    assert check.update(_snapshot(1.0, nozzle_height_m=0.06)) is None  # too high: restarts
    assert check.update(_snapshot(1.1)) is None
    assert check.update(_snapshot(3.0)) is None
    assert check.update(_snapshot(3.1)).success
    # Tilted past 20 degrees is not pointing down.
    check = wf.WaterFlowersCheck()
    check.update(_snapshot(0.0, valve_rad=0.0))
    assert check.update(_snapshot(0.1, nozzle_tilt_rad=np.deg2rad(25))).failure_mode == (
        "valve_opened_early"
    )


def test_the_check_names_a_right_slip_before_the_valve_opened():
    check = wf.WaterFlowersCheck()
    check.update(_snapshot(0.0, valve_rad=0.1))
    outcome = None
    for k in range(1, 4):
        outcome = check.update(_snapshot(0.1 * k, valve_rad=0.1, right_holding=False))
    assert outcome.failure_mode == "right_valve_not_opened"
    assert outcome.details["right_slipped"] == 1.0


def test_a_robot_scene_builds_both_arms_and_every_part():
    layout = TASK.sample_layout(np.random.default_rng(5), None)
    robot = build_robot_model(TASK, layout)
    assert set(robot.object_geoms) == {wf.HEAD, wf.HANDLE, wf.POT}
    assert all(len(ids) for ids in robot.object_geoms.values())


def test_the_controller_gates_and_cages_each_arm_on_its_own():
    """One bimanual chunk (G.3): the left's plan closes at a pose 10 cm away while the right's
    jumps 1 m; the left's close gate holds its close until it arrives, the right alone is
    caged, and each arm's EMA follows its own plan."""
    controller = ChunkController()
    T0 = np.stack([make_T(np.eye(3), np.array([-0.2, 0.0, 0.5])), make_T(np.eye(3), np.zeros(3))])
    controller.reset(T0)
    K = 50
    positions = np.repeat(T0[None, :, :3, 3], K, axis=0)
    positions[:, 0] += [0.1, 0.0, 0.0]  # the left goes to its close pose
    positions[:, 1] += [1.0, 0.0, 0.0]  # the right jumps
    grasp = np.zeros((K, 2))
    grasp[:, 0] = 1.0
    chunk = ScriptedChunk(positions, np.repeat(T0[None, :, :3, :3], K, axis=0), grasp,
                          np.ones(2, dtype=bool))  # fmt: skip
    measured = T0.copy()
    measured[:, 0, 3] += 0.01  # both arms on their way, 0.1 m/s
    first = controller.update(chunk, measured)
    assert not first.closed[0] and not first.closed[1]  # the left's close waits for the arm
    assert first.caged[1] and not first.caged[0]
    assert np.linalg.norm(first.T_ref_ee[1, :3, 3] - T0[1, :3, 3]) == pytest.approx(0.08)
    assert first.T_ref_ee[0, 0, 3] == pytest.approx(-0.2 + 0.05)  # EMA 0.5 towards its plan
    measured = first.T_ref_ee.copy()
    measured[0, :3, 3] = positions[0, 0]  # the left has arrived; the right still travels
    second = controller.update(chunk, measured)
    assert second.closed[0] and not second.closed[1]
