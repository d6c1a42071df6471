"""Preprocessing a rotating part (issue 32 item 3): the hinge rule of tasks/latching.py turns
Adjust Table's handle with the hand about the axis it estimates from the pinch path, the tokens
stay continuous through every full turn, and phases keep the whole turn as manipulation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.constants import POSE9, TOKEN_E_T_RH, TOKEN_REF_T_E
from schemas.geometry import make_T, rotation_angle
from schemas.task_specs import ADJUST_TABLE, SERVE_BREAD, load_task_file
from sim_eval.tasks import adjust_table as at
from sim_eval.tasks import get_task
from tasks.latching import fit_circle, latch_objects
from tasks.tokens import build_tokens
from tests.fixtures.synthetic import stage_keys

TASK = get_task("adjust_table")
FPS = 30


def _turn(seed: int, sweep_error_m: float = 0.05, pinch_sigma_m: float = 0.0015):
    """A scripted Adjust Table turn at 30 fps: the true pinch with noise smoothed as
    retargeting would leave it, the true handle, and a sweep pose `sweep_error_m` off."""
    layout = TASK.sample_layout(np.random.default_rng(seed), None)
    demo = TASK.script(layout, np.random.default_rng(seed + 1), None)
    t = np.arange(0.0, demo.duration_s, 1 / FPS)
    held = demo.grasped(t)
    T_pinch = demo.pinch_pose(t)[0]
    rng = np.random.default_rng(seed + 2)
    kernel = np.ones(5) / 5
    noise = np.stack(
        [np.convolve(rng.normal(0, pinch_sigma_m, len(t)), kernel, "same") for _ in range(3)], 1
    )
    T_pinch[:, :3, 3] += noise
    T_handle = demo.object_poses(t)[at.HANDLE]
    first = int(np.argmax(held))
    T_sweep = T_handle[first].copy()
    T_sweep[:3, 3] += sweep_error_m * np.array([0.0, 0.8, -0.6])  # along a viewing ray
    T_ee = np.stack([np.tile(make_T(np.eye(3), np.full(3, 5.0)), (len(t), 1, 1)), T_pinch], 1)
    closed = np.stack([np.zeros(len(t), bool), held], 1)
    crank = demo.joint_positions(t)[at.CRANK]
    return layout, T_ee, closed, T_sweep, T_handle, crank


def _tokens(T_ee: np.ndarray, closed: np.ndarray, T_objects: np.ndarray) -> np.ndarray:
    valid = np.array([[False, True]] * len(T_ee))
    return build_tokens(T_ee, valid, closed, T_objects, np.ones((len(T_ee), 1), bool))[0]


def _steps(tokens: np.ndarray) -> np.ndarray:
    """(N - 1, 2) the largest frame-to-frame change of the right hand's and the handle's
    9-vectors (REF_T_E and E_T_RH)."""
    blocks = [(1, TOKEN_REF_T_E), (2, TOKEN_REF_T_E), (2, TOKEN_E_T_RH)]
    diff = [np.abs(np.diff(tokens[:, e, b], axis=0)).max(axis=1) for e, b in blocks]
    return np.stack([diff[0], np.maximum(diff[1], diff[2])], axis=1)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_handle_follows_the_hand_on_the_crank_circle_through_three_turns(seed):
    layout, T_ee, closed, T_sweep, T_handle, crank = _turn(seed)
    result = latch_objects(T_ee, closed, np.ones_like(closed), T_sweep[None], hinged=[0])
    held = closed[:, 1]
    assert (result.holder[held, 0] == 1).all()
    T_est = result.T_ref_objects[:, 0]
    # Its position on the circle: after the onset's sweep error has faded (a quarter turn).
    settled = held & (crank - crank[held][0] > np.pi / 2)
    error = np.linalg.norm(T_est[settled, :3, 3] - T_handle[settled, :3, 3], axis=1)
    assert np.median(error) < 0.015
    # Its orientation turned by the crank's angle (the sweep's orientation is the truth here).
    R_err = rotation_angle(T_est[settled, :3, :3], T_handle[settled, :3, :3])
    assert np.rad2deg(np.median(R_err)) < 5.0
    # The axis the pinch path gives (what latching fitted last), within 5 degrees.
    circle = fit_circle(T_ee[held, 1, :3, 3])
    axis = np.asarray(layout.joint(at.CRANK).axis_world)
    assert np.rad2deg(np.arccos(abs(circle.normal @ axis))) < 5.0
    # Released, the handle stays where the hand left it.
    after = np.flatnonzero(held)[-1] + 1
    np.testing.assert_allclose(T_est[after:], np.broadcast_to(T_est[after], T_est[after:].shape))


@pytest.mark.parametrize("seed", [0, 1])
def test_tokens_stay_continuous_through_every_full_turn(seed):
    _, T_ee, closed, T_sweep, T_handle, crank = _turn(seed)
    result = latch_objects(T_ee, closed, np.ones_like(closed), T_sweep[None], hinged=[0])
    tokens = _tokens(T_ee, closed, result.T_ref_objects)
    truth = _tokens(T_ee, closed, T_handle[:, None])
    held = np.flatnonzero(closed[:, 1])
    steps, true_steps = _steps(tokens)[held[:-1]], _steps(truth)[held[:-1]]
    turns = (crank[held] - crank[held][0]) / (2 * np.pi)
    assert turns[-1] > 3.0
    # No step beyond the frame-to-frame motion: at most 3 times the largest step the true
    # handle's tokens take, and every full turn (each wrap of the angle) as smooth as the rest.
    assert (steps <= 3 * true_steps.max(axis=0) + 1e-3).all(), steps.max(axis=0)
    for k in (1, 2, 3):
        wrap = np.argmin(np.abs(turns - k))
        around = steps[max(wrap - 3, 0) : wrap + 3]
        assert (around <= 3 * true_steps.max(axis=0) + 1e-3).all()


@settings(max_examples=20, deadline=None)
@given(
    rotvec=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    radius=st.floats(0.03, 0.3),
    arc_deg=st.floats(120, 1080),
    seed=st.integers(0, 1000),
)
def test_a_noisy_arc_with_outliers_fits_its_axis_and_circle(rotvec, radius, arc_deg, seed):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rotvec).as_matrix()
    centre = rng.uniform(-1, 1, 3)
    a = np.deg2rad(np.linspace(0, arc_deg, 200))
    points = centre + (np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1) * radius) @ R.T
    points += rng.normal(0, 0.001, points.shape)
    # A tenth of the path up to 2 cm off (an approach, a slip); not the ends, whose angles
    # are the path's span.
    points[1 + rng.choice(198, 20, replace=False)] += rng.uniform(-0.02, 0.02, (20, 3))
    circle = fit_circle(points)
    assert np.rad2deg(np.arccos(min(abs(circle.normal @ R[:, 2]), 1.0))) < 5.0  # issue 32
    assert np.linalg.norm(circle.centre - centre) < 0.003 + 0.02 * radius
    assert circle.radius_m == pytest.approx(radius, abs=0.003 + 0.02 * radius)
    # Counter-clockwise about the normal: the angles grow along the path.
    assert circle.angles_rad[-1] - circle.angles_rad[0] == pytest.approx(
        np.sign(circle.normal @ R[:, 2]) * np.deg2rad(arc_deg), abs=np.deg2rad(3) + 0.005 / radius
    )


@settings(max_examples=10, deadline=None)
@given(
    rotvec=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    shift=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
)
def test_the_hinge_rule_is_equivariant_under_a_change_of_frame(rotvec, shift):
    G = make_T(Rotation.from_rotvec(rotvec).as_matrix(), np.array(shift))
    _, T_ee, closed, T_sweep, _, _ = _turn(0)
    valid = np.ones_like(closed)
    a = latch_objects(T_ee, closed, valid, T_sweep[None], hinged=[0])
    b = latch_objects(G @ T_ee, closed, valid, (G @ T_sweep)[None], hinged=[0])
    np.testing.assert_allclose(G @ a.T_ref_objects, b.T_ref_objects, atol=1e-6)


def test_the_spec_declares_the_kind_of_joint_and_nothing_else(tmp_path):
    assert ADJUST_TABLE.hinged_indices == [0] and SERVE_BREAD.hinged_indices == []
    # A part without a joint serialises as before (the artefact keys of the other tasks).
    assert all("joint" not in o for o in SERVE_BREAD.model_dump()["objects"])
    assert ADJUST_TABLE.model_dump()["objects"][0]["joint"] == "hinge"
    path = tmp_path / "valve.toml"
    path.write_text(
        'arms = ["right"]\n[[objects]]\nname = "valve"\nprompt = "valve"\njoint = "hinge"\n'
        "appearance = { hsv_low = [0, 0, 0], hsv_high = [10, 255, 255] }\n"
    )
    assert load_task_file(path, "valve").hinged_indices == [0]


@pytest.mark.slow
def test_preprocessing_an_adjust_table_recording_keeps_the_turn_and_continuous_tokens(
    tmp_path, monkeypatch
):
    """A whole synthetic recording through the stages: the grasp lies inside one kept episode,
    the handle is latched through it and its tokens take no step beyond 3 times the hand's
    largest (the pinch moves about 3 mm a frame; the handle 6.5 cm from the axis)."""
    from sim_eval.ground_truth import read_ground_truth
    from sim_eval.synth import SynthParams, generate_episode
    from tasks import pipeline
    from tasks.phases import KEPT_MODES

    monkeypatch.setenv("HUMANEGO_DATA_DIR", str(tmp_path / "data"))
    upload = generate_episode("adjust_table", 3, tmp_path / "up", SynthParams())
    keys = stage_keys(upload, ADJUST_TABLE)
    d, p, rows_key = keys["decode"], keys["phases"], keys["rows"]
    gt = read_ground_truth(upload)
    t = pipeline.load_decoded(d).arrays.timestamps_ns
    g0, g1 = gt.scene["grasp_ns"]
    grasped = np.flatnonzero((t >= g0) & (t <= g1))
    modes = pipeline.load_phases(p).modes
    assert np.isin(modes[grasped], KEPT_MODES).all()  # the head may move; the turn is kept
    (rows,) = [
        e for e in pipeline.load_rows(rows_key) if e.first_frame <= grasped[0] <= e.last_frame
    ]
    assert rows.last_frame >= grasped[-1]
    held = np.flatnonzero(rows.grasp_closed[:, 1])
    assert len(held) >= 0.9 * len(grasped)
    moved = np.linalg.norm(np.diff(rows.T_ref_objects[held, 0, :3, 3], axis=0), axis=1)
    assert moved.sum() > 3 * 2 * np.pi * at.CRANK_RADIUS_M * 0.9  # latched through 3 turns
    hand = np.abs(np.diff(rows.ict[held, 1, TOKEN_REF_T_E], axis=0)).max(axis=1)
    for block in (TOKEN_REF_T_E, TOKEN_E_T_RH):
        assert block.stop - block.start == POSE9
        step = np.abs(np.diff(rows.ict[held, 2, block], axis=0)).max(axis=1)
        assert step.max() <= 3 * max(hand.max(), np.deg2rad(4.4)), (block, step.max())
