"""Simulated robot evaluation: scene, camera, IK, controller, frontend, success checks, logs."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from schemas.geometry import rotation_angle
from schemas.task_specs import SERVE_BREAD
from sim_eval.controller import MAX_STEP_RAD, ChunkController, ControllerParams, waypoint_indices
from sim_eval.env import RobotEnv
from sim_eval.evaluate import (
    AgentSpec,
    EvalParams,
    run_evaluation,
    start_frontend,
    wilson_interval,
)
from sim_eval.frontend import FrontendParams
from sim_eval.ik import ArmIK, IKParams, ee_pose_world
from sim_eval.mcap_log import read_log
from sim_eval.oracle import ScriptedChunk
from sim_eval.probe import grasp_rule_fires, probe_policy, write_probe
from sim_eval.robot import (
    SEG_ARM,
    SEG_FIRST_OBJECT,
    build_robot_model,
    vertical_fov_deg,
)
from sim_eval.tasks import get_task
from sim_eval.tasks.serve_bread import ContactSnapshot, ServeBreadCheck

SERVE = get_task("serve_bread")


@pytest.fixture(scope="module")
def robot():
    return build_robot_model(SERVE, SERVE.sample_layout(np.random.default_rng(3)))


@pytest.fixture(scope="module")
def env_obs():
    env = RobotEnv(SERVE)
    obs = env.reset(5)
    yield env, obs
    env.close()


# --- scene and camera ------------------------------------------------------------------------


def test_scene_has_two_prefixed_arms_the_static_camera_and_grasp_contacts(robot):
    model = robot.model
    for side in ("left", "right"):
        assert model.actuator(f"{side}_joint_0").id >= 0
        assert model.site(f"{side}_ee_site").id >= 0
        assert model.eq_active0.sum() == 2  # each arm's finger coupling came with it
    assert model.camera("static").id >= 0
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and model.opt.impratio == 10
    pads = [
        g
        for g in range(model.ngeom)
        if "carriage" in model.body(model.geom_bodyid[g]).name and model.geom_contype[g]
    ]
    assert len(pads) == 12
    assert all(model.geom_friction[g, 0] == 2.0 and model.geom_condim[g] == 4 for g in pads)
    base_l, base_r = (robot.arms[s].T_world_base[:3, 3] for s in ("left", "right"))
    assert base_l[0] < base_r[0] and abs(base_l[1] - base_r[1]) < 1e-9  # side by side


def test_d405_horizontal_fov_becomes_the_vertical_fovy(robot):
    expected = math.degrees(2 * math.atan(math.tan(math.radians(87) / 2) * 240 / 320))
    assert vertical_fov_deg(87.0, 320, 240) == pytest.approx(expected)
    assert robot.model.cam_fovy[robot.model.camera("static").id] == pytest.approx(expected)
    assert robot.model.cam_fovy[robot.model.camera("right_cam").id] == pytest.approx(expected)
    assert robot.K[0, 0] == pytest.approx(160 / math.tan(math.radians(43.5)))


def test_camera_sits_behind_and_above_the_arms_looking_down(robot):
    eye = robot.T_world_cam[:3, 3]
    view = robot.T_world_cam[:3, 2]
    assert eye[1] < robot.arms["right"].T_world_base[1, 3]
    assert eye[2] > robot.layout.table_height_m + 0.5 and view[2] < -0.5


def test_intrinsics_and_pose_project_objects_onto_their_segmentation(env_obs):
    env, obs = env_obs
    K, T_cam_world = env.robot.K, np.linalg.inv(env.robot.T_world_cam)
    # The plate's centre (the bread may hide behind the arm's start pose above it).
    p = T_cam_world @ np.append(env.object_poses_world()["plate"][:3, 3], 1.0)
    u, v = (K @ p[:3])[:2] / p[2]
    assert obs.segmentation[round(v), round(u)] == SEG_FIRST_OBJECT + 1


# --- IK and EE frame --------------------------------------------------------------------------


def test_ik_reaches_a_reachable_pose_within_a_millimetre(robot):
    ik = ArmIK(robot, "right")
    data = mujoco.MjData(robot.model)
    arm = robot.arms["right"]
    data.qpos[arm.qpos] = [0.3, 1.2, 1.0, -0.4, 0.2, 0.5]
    mujoco.mj_kinematics(robot.model, data)
    target = ee_pose_world(robot, data, arm)
    result = ik.solve(target, np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0]))
    assert result.converged and result.position_error_m < 1e-3
    data.qpos[arm.qpos] = result.q
    mujoco.mj_kinematics(robot.model, data)
    reached = ee_pose_world(robot, data, arm)
    assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-3
    assert rotation_angle(reached[:3, :3], target[:3, :3]) < 0.01


def test_ik_gives_up_tilt_not_position_or_yaw_on_a_pose_past_the_elbow_limit(robot):
    from scipy.spatial.transform import Rotation

    data = mujoco.MjData(robot.model)
    arm = robot.arms["right"]
    folded = np.array([-0.57, 2.5, 2.36, -1.2, 0.44, 1.0])  # the elbow (joint 3) at its limit
    data.qpos[arm.qpos] = folded
    mujoco.mj_kinematics(robot.model, data)
    target = ee_pose_world(robot, data, arm)
    target[:3, :3] = Rotation.from_rotvec([0.0, np.deg2rad(25), 0.0]).as_matrix() @ target[:3, :3]
    whole = ArmIK(robot, "right", IKParams(tilt_weight_m=0.03)).solve(target, folded, False)
    relaxed = ArmIK(robot, "right").solve(target, folded, restarts=False)
    assert not whole.converged and whole.position_error_m > 0.02  # one weight: 2.7 cm short
    assert relaxed.position_error_m < 0.002
    data.qpos[arm.qpos] = relaxed.q
    mujoco.mj_kinematics(robot.model, data)
    error = Rotation.from_matrix(target[:3, :3] @ ee_pose_world(robot, data, arm)[:3, :3].T)
    assert abs(error.as_rotvec()[2]) < np.deg2rad(1)  # the jaw's yaw is kept


def test_ee_frame_is_between_the_pads_x_across_the_jaws_y_towards_the_fingers(robot):
    data = mujoco.MjData(robot.model)
    arm = robot.arms["right"]
    data.qpos[arm.qpos] = [0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    mujoco.mj_kinematics(robot.model, data)
    T = ee_pose_world(robot, data, arm)
    left = data.body("right_carriage_left").xpos
    right = data.body("right_carriage_right").xpos
    jaw = (left - right) / np.linalg.norm(left - right)
    assert abs(jaw @ T[:3, 0]) > 0.999
    wrist = data.body("right_link_6").xpos
    assert (T[:3, 3] - wrist) @ T[:3, 1] > 0.1  # fingers ahead of the wrist along y
    assert np.allclose(np.cross(T[:3, 0], T[:3, 1]), T[:3, 2])


# --- controller -------------------------------------------------------------------------------


def _chunk(positions, grasp=None, hand_mask=(False, True)):
    k = len(positions)
    pos = np.zeros((k, 2, 3))
    pos[:, 1] = positions
    rot = np.broadcast_to(np.eye(3), (k, 2, 3, 3)).copy()
    g = np.zeros((k, 2)) if grasp is None else grasp
    return ScriptedChunk(pos, rot, g, np.array(hand_mask))


# Both arms at the REF origin; measured there too, so the close gate sees an arm at rest.
HOME = np.broadcast_to(np.eye(4), (2, 4, 4)).copy()


def test_waypoints_start_at_the_look_ahead_and_step_by_the_stride():
    assert waypoint_indices(ControllerParams()).tolist() == list(range(25, 50, 2))


def test_first_target_is_the_ema_of_the_look_ahead_step_inside_the_cage():
    ctl = ChunkController()
    ctl.reset(HOME)
    positions = np.zeros((50, 3))
    positions[:, 0] = np.arange(50) * 0.001  # step 25 is 2.5 cm ahead
    out = ctl.update(_chunk(positions), HOME)
    assert out.T_ref_ee[1, 0, 3] == pytest.approx(0.5 * 0.025)
    assert out.T_ref_ee[0, 0, 3] == 0.0  # the absent arm is not driven
    assert not out.caged.any()


def _turning_chunk(distance_m: float):
    """Every step `distance_m` away along the diagonal, turned 90 degrees about z."""
    chunk = _chunk(np.full((50, 3), distance_m / np.sqrt(3)))
    chunk.rotations[:, 1] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return chunk


def test_safety_cage_limits_position_and_rotation_steps_independently():
    ctl = ChunkController(ControllerParams(couple_cage=False))
    ctl.reset(HOME)
    out = ctl.update(_turning_chunk(2.0), HOME)
    assert np.linalg.norm(out.T_ref_ee[1, :3, 3]) == pytest.approx(0.08)
    assert rotation_angle(out.T_ref_ee[1, :3, :3], np.eye(3)) == pytest.approx(MAX_STEP_RAD)
    assert out.caged[1]


def test_coupled_cage_shrinks_position_and_rotation_by_the_same_fraction():
    ctl = ChunkController()
    ctl.reset(HOME)
    # EMA 0.5: the wanted step is 5 cm and 45 degrees; the rotation limit cuts it to
    # MAX_STEP_RAD, and the position moves the same fraction of its 5 cm, not the whole 5 cm.
    out = ctl.update(_turning_chunk(0.1), HOME)
    fraction = MAX_STEP_RAD / (np.pi / 4)
    assert rotation_angle(out.T_ref_ee[1, :3, :3], np.eye(3)) == pytest.approx(MAX_STEP_RAD)
    assert np.linalg.norm(out.T_ref_ee[1, :3, 3]) == pytest.approx(0.05 * fraction)
    assert out.caged[1]


def test_gripper_closes_when_any_step_exceeds_the_threshold_and_the_latch_holds_it():
    grasp = np.zeros((50, 2))
    grasp[49, 1] = 0.61
    paper = ChunkController(ControllerParams(grasp_horizon=50))  # the whole chunk
    paper.reset(HOME)
    assert paper.update(_chunk(np.zeros((50, 3)), grasp), HOME).closed.tolist() == [False, True]
    grasp[49, 1] = 0.59
    assert not paper.update(_chunk(np.zeros((50, 3)), grasp), HOME).closed.any()
    near = ChunkController()  # the default reads steps 0-10
    near.reset(HOME)
    grasp[49, 1] = grasp[11, 1] = 0.61
    assert not near.update(_chunk(np.zeros((50, 3)), grasp), HOME).closed.any()
    grasp[10, 1] = 0.61
    assert near.update(_chunk(np.zeros((50, 3)), grasp), HOME).closed[1]
    latched = ChunkController(ControllerParams(grasp_latch=True))
    latched.reset(HOME)
    latched.update(_chunk(np.zeros((50, 3)), np.ones((50, 2))), HOME)
    assert latched.update(_chunk(np.zeros((50, 3))), HOME).closed[1]


def test_closed_gripper_opens_when_the_executed_step_plans_it_open():
    def grasp_until(step: int) -> np.ndarray:
        grasp = np.zeros((50, 2))
        grasp[:step, 1] = 1.0
        return grasp

    for release_at_waypoint, opens in ((True, True), (False, False)):
        ctl = ChunkController(ControllerParams(release_at_waypoint=release_at_waypoint))
        ctl.reset(HOME)
        assert ctl.update(_chunk(np.zeros((50, 3)), grasp_until(50)), HOME).closed[1]
        # Step 25 still planned closed: held.
        assert ctl.update(_chunk(np.zeros((50, 3)), grasp_until(30)), HOME).closed[1]
        # Released 21 steps ahead: steps 0-10 still closed, the executed step 25 open.
        assert ctl.update(_chunk(np.zeros((50, 3)), grasp_until(21)), HOME).closed[1] != opens


def test_release_gate_opens_a_held_arm_that_has_stopped_under_a_later_planned_release():
    closed_until_40 = np.zeros((50, 2))
    closed_until_40[:40, 1] = 1.0  # the executed step 25 holds; the release is 15 steps later
    positions = np.zeros((50, 3))
    positions[40:, 2] = 0.05  # the plan's release pose: 5 cm up

    def ee_at(z: float) -> np.ndarray:
        T = np.broadcast_to(np.eye(4), (2, 4, 4)).copy()
        T[:, 2, 3] = z
        return T

    gated, plain = ChunkController(), ChunkController(ControllerParams(release_gate=False))
    for ctl in (gated, plain):
        ctl.reset(HOME)
        for _ in range(10):  # held for 1 s, still
            assert ctl.update(_chunk(positions, np.ones((50, 2))), HOME).closed[1]
    assert plain.update(_chunk(positions, closed_until_40), HOME).closed[1]  # step 25 holds
    moving = ChunkController()
    moving.reset(HOME)
    for i in range(10):
        moving.update(_chunk(positions, np.ones((50, 2))), ee_at(0.01 * i))
    assert moving.update(_chunk(positions, closed_until_40), ee_at(0.1)).closed[1]  # 10 cm/s
    assert not moving.update(_chunk(positions, closed_until_40), ee_at(0.05)).closed[1]  # there
    assert not gated.update(_chunk(positions, closed_until_40), HOME).closed[1]  # stopped
    fresh = ChunkController()
    fresh.reset(HOME)
    fresh.update(_chunk(positions, np.ones((50, 2))), HOME)
    assert fresh.update(_chunk(positions, closed_until_40), HOME).closed[1]  # held 0.1 s only


def test_close_gate_holds_a_planned_close_until_the_arm_arrives_or_stops():
    """The plan closes at step 5 at 2 cm height and lifts after; the arm is 5 cm up."""
    positions = np.zeros((50, 3))
    positions[:, 2] = np.where(np.arange(50) < 20, 0.02, 0.10)  # the lift is in the waypoints
    grasp = np.zeros((50, 2))
    grasp[5:, 1] = 1.0
    chunk = _chunk(positions, grasp)

    def ee_at(z: float) -> np.ndarray:
        T = np.broadcast_to(np.eye(4), (2, 4, 4)).copy()
        T[:, 2, 3] = z
        return T

    ctl = ChunkController(ControllerParams(close_gate=True))
    ctl.reset(ee_at(0.20))
    out = ctl.update(chunk, ee_at(0.05))  # descending 15 cm in a cycle: held open
    assert not out.closed[1]
    assert out.T_ref_ee[1, 2, 3] < 0.20  # aimed down at the close pose, not up the lift
    assert not ctl.update(chunk, ee_at(0.035)).closed[1]  # still 1.5 cm away, still moving
    assert ctl.update(chunk, ee_at(0.025)).closed[1]  # within 1 cm: closes

    blocked = ChunkController(ControllerParams(close_gate=True))
    blocked.reset(ee_at(0.05))
    assert blocked.update(chunk, ee_at(0.05)).closed[1]  # not moving (a finger on the bread)
    ungated = ChunkController(ControllerParams(close_gate=False))
    ungated.reset(ee_at(0.20))
    assert ungated.update(chunk, ee_at(0.05)).closed[1]  # the paper's rule closes at once


def test_overlap_blend_moves_gradually_from_the_old_plan_to_the_new():
    ctl = ChunkController(ControllerParams(ema_alpha=1.0))
    ctl.reset(HOME)
    ctl.update(_chunk(np.zeros((50, 3))), HOME)
    out = ctl.update(_chunk(np.full((50, 3), 0.012)), HOME)
    # First overlap waypoint: 1/12 of the new plan, 11/12 of the old one.
    assert out.T_ref_ee[1, :3, 3] == pytest.approx(np.full(3, 0.001))


# --- success check ----------------------------------------------------------------------------


def _snap(t, plate=False, table=True, grip=False, lift=0.0, speed=0.0, closed=False):
    return ContactSnapshot(t, plate, table, grip, lift, speed, closed)


def _run(check, snaps):
    for s in snaps:
        out = check.update(s)
        if out is not None:
            return out
    return check.finish()


def _grasp_and_lift(t0=0.0):
    return [
        _snap(t0 + 0.1 * i, table=False, grip=True, lift=0.05, speed=0.1, closed=True)
        for i in range(5)
    ]


def test_bread_resting_on_the_plate_after_release_is_a_success():
    snaps = _grasp_and_lift()
    snaps += [_snap(0.5 + 0.1 * i, plate=True, table=False) for i in range(8)]
    out = _run(ServeBreadCheck(), snaps)
    assert out.success and out.failure_mode is None


def test_bread_never_lifted_is_never_grasped():
    snaps = [_snap(0.1 * i, grip=True, lift=0.0, closed=True) for i in range(20)]
    assert _run(ServeBreadCheck(), snaps).failure_mode == "never_grasped"


def test_bread_tipped_up_on_the_table_is_not_grasped_and_the_trial_goes_on():
    # A trained policy's open fingers tipped the croissant 2-2.6 cm up on one end while
    # reaching for it, and closed on it tipped; counted as a grasp, the trial ended 0.5 s after
    # it fell back, as off_plate or dropped_in_transport.
    tipped = [_snap(0.1 * i, grip=True, lift=0.026, speed=0.05) for i in range(3)]
    tipped += [_snap(0.3 + 0.1 * i, grip=True, lift=0.02, closed=True) for i in range(2)]
    resting = [_snap(0.5 + 0.1 * i) for i in range(10)]
    check = ServeBreadCheck()
    assert all(check.update(s) is None for s in tipped + resting)
    assert check.finish().failure_mode == "never_grasped"
    regrasped = _grasp_and_lift(1.5) + [
        _snap(2.0 + 0.1 * i, plate=True, table=False) for i in range(8)
    ]
    assert _run(check, regrasped).success


def test_bread_leaving_a_closed_gripper_is_dropped_in_transport():
    snaps = _grasp_and_lift()
    snaps += [_snap(0.5 + 0.1 * i, table=True, closed=True) for i in range(10)]
    assert _run(ServeBreadCheck(), snaps).failure_mode == "dropped_in_transport"


def test_bread_released_onto_the_table_or_the_rim_is_off_plate():
    snaps = _grasp_and_lift() + [_snap(0.5 + 0.1 * i, table=True) for i in range(10)]
    assert _run(ServeBreadCheck(), snaps).failure_mode == "off_plate"
    draped = _grasp_and_lift() + [_snap(0.5 + 0.1 * i, plate=True, table=True) for i in range(10)]
    assert _run(ServeBreadCheck(), draped).failure_mode == "off_plate"


def test_bread_still_carried_at_the_limit_is_a_timeout():
    assert _run(ServeBreadCheck(), _grasp_and_lift()).failure_mode == "timeout"


# --- frontend ---------------------------------------------------------------------------------


def test_frontend_lifts_objects_by_depth_and_builds_tokens_and_image(env_obs):
    env, obs = env_obs
    frontend = start_frontend(env)
    objects = frontend.objects
    by_keypoints = start_frontend(env, FrontendParams(object_position="keypoint_centroid")).objects
    truth = env.object_poses_world()
    T_cam_world = np.linalg.inv(env.robot.T_world_cam)
    for lifted, centroid, name in zip(objects, by_keypoints, ["croissant", "plate"], strict=True):
        true_cam = (T_cam_world @ truth[name])[:3, 3]
        # Both within the visible-surface bias (the bottom is not seen): in this seed's first
        # observation the arm's start pose hides part of the bread, which moved the lifted
        # position of what is left 3.3 cm; the scene capture has the arms at home.
        assert np.linalg.norm(lifted.T_cam_obj[:3, 3] - true_cam) < 0.01
        assert np.linalg.norm(centroid.T_cam_obj[:3, 3] - true_cam) < 0.015
        assert len(lifted.keypoints_obj) >= 16
        # The training frontend's estimator: the lifted contour keypoints' centroid.
        np.testing.assert_allclose(centroid.keypoints_obj.mean(axis=0), 0.0, atol=1e-9)
    # The croissant's silhouette seen from above and behind lies towards the camera, as the
    # human pipeline's estimate does; the centre of all points' extent less so.
    distance = [np.linalg.norm(o[0].T_cam_obj[:3, 3]) for o in (by_keypoints, objects)]
    assert distance[0] < distance[1]
    scene = env.scene_observation
    bread = SEG_FIRST_OBJECT + [o.name for o in SERVE_BREAD.objects].index("croissant")
    assert np.count_nonzero(scene.segmentation == bread) > np.count_nonzero(
        obs.segmentation == bread
    )
    arm_mask = frontend.arm_mask(obs.segmentation, tuple(SEG_ARM.values()))
    out = frontend.step(obs.rgb, arm_mask, obs.T_cam_ee, obs.gripper_opening, obs.gripper_closed)
    assert out.image.shape == (240, 320, 3) and out.image.dtype == np.uint8
    assert out.ict_mask[:4].tolist() == [False, True, True, True]  # right arm, bread, plate
    assert out.anchor_uv is not None and np.all((out.anchor_uv >= 0) & (out.anchor_uv <= 1))
    assert not np.array_equal(out.image[arm_mask], obs.rgb[arm_mask])  # the arm was inpainted


# --- logs and statistics ----------------------------------------------------------------------


def test_wilson_interval_matches_the_closed_form():
    low, high = wilson_interval(38, 40)
    assert low == pytest.approx(0.8350, abs=1e-3) and high == pytest.approx(0.9862, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(20, 40)[0] == pytest.approx(1 - wilson_interval(20, 40)[1])


def test_evaluation_rows_round_trip_through_the_registry(sqlite_registry):
    from storage.evaluations import evaluations, save_evaluation
    from storage.registry.models import Evaluation

    row = Evaluation(
        id="eval-1", run_id="oracle", policy="oracle", task="serve_bread", condition="nominal",
        seeds=[0, 1], trials_detail=[{"seed": 0, "success": True}], trials=2, successes=1,
        success_rate=0.5, ci_low=0.09, ci_high=0.91, failures={"timeout": 1}, out_dir="/x",
    )  # fmt: skip
    save_evaluation(sqlite_registry, row)
    (back,) = evaluations(sqlite_registry)
    assert back.as_row()["success_rate"] == 0.5 and back.as_row()["failures"] == {"timeout": 1}


# --- whole trials (slow) ----------------------------------------------------------------------


@pytest.mark.slow
def test_oracle_serves_the_bread_through_the_controller(tmp_path):
    summary = run_evaluation(AgentSpec(kind="oracle"), EvalParams(trials=3), tmp_path)
    assert summary.successes == 3
    topics = read_log(tmp_path / "trial-0000.mcap")
    assert topics["/outcome"][0][1]["success"]
    # The oracle plans only reachable poses: the IK meets each target within a centimetre, and
    # the logged true croissant ends up on the plate (REF positions, 13 cm plate radius).
    assert max(max(m["ik_error_m"]) for _, m in topics["/ground_truth/ik_error"]) < 0.01
    end, plate = (
        topics[f"/ground_truth/objects/{name}"][-1][1]["pose"]["position"]
        for name in ("croissant", "plate")
    )
    assert math.dist(end.values(), plate.values()) < 0.13
    assert (tmp_path / "trial-0000.mp4").stat().st_size > 0


def test_each_condition_changes_one_factor_of_the_nominal_scene():
    from sim_eval.scenes import CONDITIONS

    def build(name):
        layout = SERVE.sample_layout(np.random.default_rng(1), CONDITIONS[name])
        return layout, build_robot_model(SERVE, layout)

    nominal_layout, nominal = build("nominal")
    camera_layout, camera = build("camera_viewpoint")
    assert np.linalg.norm(camera.T_world_cam[:3, 3] - nominal.T_world_cam[:3, 3]) > 0.05
    _, light = build("lighting")
    assert light.model.light_diffuse[0, 0] < nominal.model.light_diffuse[0, 0]
    texture_layout, _ = build("table_texture")
    assert texture_layout.condition.table_texture != nominal_layout.condition.table_texture
    _, clutter = build("distractors")
    assert (
        sum(clutter.model.geom(i).name.startswith("distractor") for i in range(clutter.model.ngeom))
        == 4
    )
    novel_layout, _ = build("novel_object")
    assert novel_layout.object("croissant").size_m[0] > nominal_layout.object("croissant").size_m[0]
    # One factor at a time: the same random draw (the plate keeps its depth; its x keeps the
    # rim-to-bread gap of the bigger bread).
    assert novel_layout.object("plate").T[1, 3] == nominal_layout.object("plate").T[1, 3]
    assert np.allclose(camera_layout.object("croissant").T, nominal_layout.object("croissant").T)


def test_evals_command_prints_the_registered_evaluations_as_json(data_settings):
    import json

    from typer.testing import CliRunner

    from flows.cli import app
    from storage.evaluations import save_evaluation
    from storage.registry import Registry
    from storage.registry.models import Evaluation

    with Registry.from_settings(data_settings) as registry:
        save_evaluation(
            registry,
            Evaluation(
                id="eval-x", run_id="run-1", policy="trained", task="serve_bread",
                condition="lighting", seeds=[0], trials_detail=[], trials=1, successes=1,
                success_rate=1.0, ci_low=0.2, ci_high=1.0, failures={}, out_dir="/x",
            ),
        )  # fmt: skip
    result = CliRunner().invoke(app, ["evals", "--json"])
    assert result.exit_code == 0, result.output
    (row,) = json.loads(result.stdout)
    assert {k: row[k] for k in ("id", "run_id", "condition", "trials", "successes")} == {
        "id": "eval-x", "run_id": "run-1", "condition": "lighting", "trials": 1, "successes": 1,
    }  # fmt: skip
    assert row["success_rate"] == 1.0


@pytest.mark.slow
def test_evaluate_flow_registers_one_oracle_evaluation(prefect_harness, data_settings):
    from flows.evaluate import evaluate
    from storage.evaluations import evaluations
    from storage.registry import Registry

    controller = ControllerParams(max_step_rad=0.1)
    frontend = FrontendParams(object_position="keypoint_centroid")
    params = EvalParams(
        trials=1, first_seed=1, plan_every=2, controller=controller, frontend=frontend
    )
    row = evaluate(policy="oracle", params=params)
    assert row["trials"] == 1 and row["successes"] == 1 and row["run_id"] == "oracle"
    with Registry.from_settings(data_settings) as registry:
        (stored,) = evaluations(registry)
    detail = stored.as_row()["trials_detail"][0]
    assert detail["success"] and read_log(Path(detail["mcap"]))["/outcome"]
    # The row says what the trials ran with, so runs with other controllers stay apart.
    assert stored.settings["plan_every"] == 2
    assert stored.settings["controller"] == controller.model_dump(mode="json")
    assert stored.settings["env"]["control_hz"] == 10.0
    assert stored.settings["frontend"] == {"object_position": "keypoint_centroid"}


def test_a_trained_agent_plans_on_the_evaluations_torch_threads(monkeypatch, tmp_path):
    import torch

    from tasks.policy.inference import Policy

    monkeypatch.setattr(Policy, "load", classmethod(lambda cls, path: f"policy of {path}"))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        agent = AgentSpec(kind="trained", run_dir=str(tmp_path)).make(EvalParams().torch_threads)
        assert agent.policy == f"policy of {tmp_path}"
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_an_in_process_evaluation_gives_the_caller_its_torch_threads_back(monkeypatch, tmp_path):
    import torch

    import sim_eval.evaluate as evaluate
    from tasks.policy.inference import Policy

    monkeypatch.setattr(Policy, "load", classmethod(lambda cls, path: "policy"))
    during = []

    def trial(env, agent, seed, out_dir, params):
        during.append(torch.get_num_threads())
        return evaluate.TrialResult(seed, True, None, 1.0, 10, 0, "a.mp4", "a.mcap")

    monkeypatch.setattr(evaluate, "run_trial", trial)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        spec = AgentSpec(kind="trained", run_dir=str(tmp_path))
        summary = evaluate.run_evaluation(spec, EvalParams(trials=2, workers=1), tmp_path)
        assert summary.successes == 2
        assert during == [1, 1]  # the trials ran on EvalParams.torch_threads ...
        assert torch.get_num_threads() == 2  # ... and the caller has its own back
    finally:
        torch.set_num_threads(before)


def test_evaluate_command_rejects_an_unknown_run_in_one_line(data_settings):
    from typer.testing import CliRunner

    from flows.cli import app

    result = CliRunner().invoke(app, ["evaluate", "--run", "run-missing", "--trials", "1"])
    assert result.exit_code == 1
    assert "training run 'run-missing': not in the registry" in result.output


class _ReachPolicy:
    """A policy with a known belief: closed at every chunk step once the hand token is within
    `reach_m` of the anchor token (both in REF), open before; it plans no motion."""

    def __init__(self, reach_m: float) -> None:
        self.reach_m = reach_m

    def plan(self, obs):
        from schemas.constants import TOKEN_REF_T_E, TOKEN_TRANSLATION_SCALE_M
        from tasks.policy.inference import ActionChunk

        hand, anchor = obs.ict[1, TOKEN_REF_T_E][:3], obs.ict[2, TOKEN_REF_T_E][:3]
        near = np.linalg.norm(hand - anchor) * TOKEN_TRANSLATION_SCALE_M < self.reach_m
        grasp = np.zeros((50, 2))
        grasp[:, 1] = float(near)
        positions = np.broadcast_to(hand * TOKEN_TRANSLATION_SCALE_M, (50, 2, 3)).copy()
        rotations = np.broadcast_to(np.eye(3), (50, 2, 3, 3))
        return ActionChunk(positions, rotations, grasp, grasp > 0.6, obs.ict_mask[:2])


def test_probe_pairs_the_policys_beliefs_with_the_oracle_rollout(tmp_path):
    rows, outcome = probe_policy(_ReachPolicy(0.06), seed=1, params=EvalParams(plan_every=2))
    assert outcome.success
    assert [r.time_s for r in rows] == pytest.approx([0.2 * i for i in range(len(rows))])
    fired = grasp_rule_fires(rows, 11, 0.6)
    before = rows[: rows.index(fired)]
    # The belief is about the frontend's lifted anchor, within about 2 cm of the true centre.
    assert 0.03 < fired.bread_distance_m < 0.08
    assert all(r.bread_distance_m > 0.03 and r.grasp.max() == 0.0 for r in before)
    assert not any(r.oracle_closed for r in before)
    csv_path, png_path = write_probe(rows, tmp_path, 1)
    assert len(csv_path.read_text().splitlines()) == len(rows) + 1
    assert png_path.read_bytes()[:4] == b"\x89PNG"
