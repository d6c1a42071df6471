"""Phase detection (appendix E.2) on a generated head-and-hand timeline with known phases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.constants import PALM_CENTER
from schemas.errors import StageError
from schemas.geometry import make_T
from tasks.phases import Mode, PhaseParams, detect_phases, head_speeds, runs

FPS = 30


def _timeline(seed: int = 0, trailing_walk: bool = False):
    """Walk 3 s, pan sweep 2 s, turn back 0.6 s, stand 10 s manipulating (a fast reach), hold 2 s.

    Returns timestamps, T_world_device, hand positions (NaN while walking) and the true labels.
    """
    rng = np.random.default_rng(seed)
    segments = [("walk", 3.0), ("sweep", 2.0), ("turn", 0.6), ("manip", 10.0), ("hold", 2.0)]
    if trailing_walk:
        segments.append(("walk_away", 2.0))
    labels = np.concatenate([[name] * int(d * FPS) for name, d in segments])
    n = len(labels)
    t = np.arange(n) / FPS
    pos = np.zeros((n, 3))
    yaw = np.zeros(n)
    walk = labels == "walk"
    pos[walk, 1] = 1.0 * t[walk]  # 1 m/s forward
    pos[~walk, 1] = pos[walk, 1][-1]
    sweep = labels == "sweep"
    ts = t[sweep] - t[sweep][0]
    yaw[sweep] = -0.3 * (1 - np.cos(np.pi * ts / 2.0))  # a pan to the right, peak 0.47 rad/s
    turn = labels == "turn"
    tt = t[turn] - t[turn][0]
    yaw[turn] = -0.6 + 0.15 * (1 - np.cos(np.pi * tt / 0.6))  # back to the workspace
    yaw[np.arange(n) > np.flatnonzero(turn)[-1]] = -0.3
    neck = np.stack([-0.08 * np.sin(yaw), 0.08 * np.cos(yaw), np.zeros(n)], axis=-1)
    pos = pos + neck - neck[0]  # the eyes sit 8 cm in front of the neck axis
    if trailing_walk:
        away = labels == "walk_away"
        pos[away, 1] -= 0.8 * (t[away] - t[away][0])
    pos[:, 2] = 1.6 + 0.015 * np.sin(2 * np.pi * 1.8 * t) * walk  # steps bob the head
    still = ~walk & ~sweep & ~turn
    pos[still] += 0.002 * np.sin(2 * np.pi * 0.3 * t[still, None] + rng.uniform(0, 6, 3))
    rotvec = np.stack([0.004 * np.sin(2 * np.pi * 0.25 * t), np.zeros(n), yaw], axis=-1)
    T = make_T(Rotation.from_rotvec(rotvec).as_matrix(), pos)

    hands = np.full((n, 2, 3), np.nan)
    seen = labels != "walk"
    hands[seen, 1] = pos[seen] + [0.1, 0.4, -0.5]
    manip_t = np.where(labels == "manip", t - t[labels == "manip"][0], -1.0)
    # A 0.4 m/s reach that starts while the head is still turning and ends 1 s into the stop.
    manip_t[labels == "turn"] = t[labels == "turn"] - t[labels == "manip"][0]
    reach = (manip_t >= -0.2) & (manip_t < 1.0)
    hands[reach, 1, 1] += 0.4 * (manip_t[reach] + 0.2)
    hands[manip_t >= 1.0, 1, 1] += 0.48
    carry = (manip_t >= 5.0) & (manip_t < 5.5)  # one fast move in the middle, 0.3 m/s
    hands[carry, 1, 2] += 0.3 * (manip_t[carry] - 5.0)
    hands[manip_t >= 5.5, 1, 2] += 0.15
    slow = manip_t >= 1.0  # otherwise slow manipulation, 5 cm/s circles
    hands[slow, 1, 0] += 0.05 / (2 * np.pi * 0.3) * np.sin(2 * np.pi * 0.3 * manip_t[slow])
    hands[labels == "hold", 1] = hands[np.flatnonzero(labels == "manip")[-1], 1]
    hands[:, 1] += rng.normal(scale=0.002, size=(n, 3)) * seen[:, None]  # tracker noise
    return (t * 1e9).astype(np.int64), T, hands, labels, reach, carry


def _middle(labels: np.ndarray, name: str, margin: int = 12) -> np.ndarray:
    idx = np.flatnonzero(labels == name)
    return idx[margin:-margin]


def test_timeline_phases_land_in_their_modes():
    ts, T, hands, labels, reach, _ = _timeline()
    modes = detect_phases(ts, T, hands).modes
    assert (modes[_middle(labels, "walk")] == Mode.FORWARD).all()
    assert np.mean(modes[_middle(labels, "sweep", 15)] == Mode.ROTATE) > 0.9
    assert (modes[np.flatnonzero(reach)[-20:-3]] == Mode.TRANSITION).all()  # reach trimmed
    core = np.flatnonzero(labels == "manip")[np.flatnonzero(reach)[-1] + 5 :]
    core = core[np.isin(core, np.flatnonzero(labels == "manip"))]
    assert (modes[core[:-30]] == Mode.MANIP).all()  # the fast move inside the core stays
    assert (modes[_middle(labels, "hold", 3)] == Mode.FINISHED).all()


def test_frame_demotion_drops_every_fast_hand_frame():
    ts, T, hands, _, _, carry = _timeline()
    modes = detect_phases(ts, T, hands, PhaseParams(hand_demotion="frames")).modes
    assert (modes[np.flatnonzero(carry)[3:-3]] == Mode.TRANSITION).all()
    assert len(runs(np.isin(modes, [Mode.MANIP, Mode.FINISHED]))) == 2


def test_kept_frames_are_manipulation_and_hold_only():
    ts, T, hands, labels, _, _ = _timeline(seed=1, trailing_walk=True)
    result = detect_phases(ts, T, hands)
    kept = np.isin(result.modes, [Mode.MANIP, Mode.FINISHED])
    assert np.isin(labels[kept], ["manip", "hold"]).all()
    assert np.mean(kept[labels == "manip"]) > 0.8
    assert (result.modes[labels == "walk_away"][10:] == Mode.FORWARD).all()
    assert (result.modes[_middle(labels, "hold", 10)] == Mode.FINISHED).all()


def test_an_episode_is_a_contiguous_kept_run_ending_in_the_final_hold():
    ts, T, hands, _, _, _ = _timeline(seed=2)
    result = detect_phases(ts, T, hands)
    assert result.episodes == runs(np.isin(result.modes, [Mode.MANIP, Mode.FINISHED]))
    [(first, last)] = result.episodes
    assert result.modes[first] == Mode.MANIP and result.modes[last] == Mode.FINISHED


def test_short_stop_is_not_manipulation():
    n = 120
    ts = (np.arange(n) / FPS * 1e9).astype(np.int64)
    y = np.cumsum(np.where((np.arange(n) >= 50) & (np.arange(n) < 60), 0.0, 1.0 / FPS))
    T = make_T(np.tile(np.eye(3), (n, 1, 1)), np.stack([np.zeros(n), y, np.zeros(n)], -1))
    modes = detect_phases(ts, T, np.full((n, 2, 3), np.nan)).modes
    assert not np.isin(modes, [Mode.MANIP, Mode.FINISHED]).any()  # a 10-frame pause


def test_manip_starts_after_the_minimum_hold_and_half_the_buffer():
    n = 200
    ts = (np.arange(n) / FPS * 1e9).astype(np.int64)
    v = np.where(np.arange(n) < 100, 0.5, 0.0)
    y = np.concatenate([[0.0], np.cumsum(v[:-1] / FPS)])
    T = make_T(np.tile(np.eye(3), (n, 1, 1)), np.stack([np.zeros(n), y, np.zeros(n)], -1))
    p = PhaseParams()
    modes = detect_phases(ts, T, np.full((n, 2, 3), np.nan), p).modes
    speed, _ = head_speeds(ts, T, p.speed_smoothing_frames)
    stop = int(np.argmax(speed < p.v_stop_mps))
    half = p.transition_buffer_frames // 2
    manip_start = stop + p.min_stop_hold_frames - 1 + half
    assert (modes[: stop - half] == Mode.FORWARD).all()
    assert (modes[stop - half : manip_start] == Mode.TRANSITION).all()
    assert np.isin(modes[manip_start:], [Mode.MANIP, Mode.FINISHED]).all()


def test_head_speeds_are_metres_and_radians_per_second():
    n = 60
    ts = (np.arange(n) / FPS * 1e9).astype(np.int64) + 123_456_789
    t = np.arange(n) / FPS
    T = make_T(
        Rotation.from_rotvec(np.outer(0.2 * t, [0, 0, 1])).as_matrix(),
        np.outer(0.05 * t, [1, 0, 0]),
    )
    v, w = head_speeds(ts, T, smoothing_frames=5)
    np.testing.assert_allclose(v, 0.05, rtol=1e-6)
    np.testing.assert_allclose(w, 0.2, rtol=1e-6)


def test_non_increasing_timestamps_are_one_clear_error():
    T = np.tile(np.eye(4), (3, 1, 1))
    with pytest.raises(StageError, match="strictly increasing"):
        detect_phases(np.array([0, 10, 10]), T, np.zeros((3, 2, 3)))


def test_phases_keep_the_synthetic_manipulation_and_little_else(synthetic_frames):
    arrays, truth = synthetic_frames.arrays, synthetic_frames.truth
    palms = np.where(arrays.valid[..., None], arrays.landmarks_world[:, :, PALM_CENTER], np.nan)
    modes = detect_phases(arrays.timestamps_ns, arrays.T_world_device, palms).modes
    phase = truth.array("phase")
    kept = np.isin(modes, [Mode.MANIP, Mode.FINISHED])
    assert np.mean(kept[phase == "manipulation"]) >= 0.90
    assert np.mean(~np.isin(phase[kept], ["manipulation", "hold"])) <= 0.03
    assert (modes[phase == "hold"][-20:] == Mode.FINISHED).all()
