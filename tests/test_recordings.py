"""Recording readers and MPS writers on the real Aria test data and on fixture uploads."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from projectaria_tools.core import calibration, mps

from schemas.constants import INDEX_MCP, WRIST
from schemas.geometry import make_T, quat_xyzw_to_matrix, rotation_angle, transform_points
from tasks.recordings import AriaRecording, FramesRecording, open_recording
from tasks.recordings.mps_data import (
    HAND_MAX_GAP_NS,
    HandTrack,
    Trajectory,
    interpolate_hands,
    read_hand_tracking,
    read_trajectory,
)
from tasks.recordings.mps_format import (
    HAND_TRACKING_V1_COLUMNS,
    HAND_TRACKING_V2_COLUMNS,
    TRAJECTORY_COLUMNS,
    hand_wrist_frames,
    write_closed_loop_trajectory,
    write_hand_tracking_results,
    write_online_calibration,
)
from tests.fixtures.recordings import (
    DEVICE_CALIBRATION,
    FRAMES_COUNT,
    FRAMES_SIZE,
    MPS_SAMPLE,
    RECORDING_VRS_TIMESTAMPS_NS,
    _frames_images,
)

SAMPLE_TRAJECTORY = MPS_SAMPLE / "trajectory" / "closed_loop_trajectory.csv"
SAMPLE_HANDS_V1 = MPS_SAMPLE / "hand_tracking" / "hand_tracking_results_v1.csv"
SAMPLE_HANDS_V2 = MPS_SAMPLE / "hand_tracking" / "hand_tracking_results_v2.csv"


def _header(path: Path) -> tuple[str, ...]:
    with path.open() as f:
        return tuple(next(csv.reader(f)))


# --- real files ----------------------------------------------------------------------------------
def test_column_lists_match_the_real_mps_headers() -> None:
    assert _header(SAMPLE_HANDS_V2) == HAND_TRACKING_V2_COLUMNS
    assert _header(SAMPLE_HANDS_V1) == HAND_TRACKING_V1_COLUMNS
    assert len(HAND_TRACKING_V2_COLUMNS) == 155
    assert _header(SAMPLE_TRAJECTORY)[:20] == TRAJECTORY_COLUMNS


def test_mps_sample_trajectory_reads_all_rows_in_device_time_ns() -> None:
    trajectory = read_trajectory(SAMPLE_TRAJECTORY)
    assert len(trajectory.timestamps_ns) == 11_517
    assert trajectory.timestamps_ns[0] == 149_202_610_000  # 149202610 µs in the file
    first_row = np.array([0.500638545, 0.496952726, -0.477400195, 0.523916109])
    R = trajectory.T_world_device[0, :3, :3]
    assert rotation_angle(R, quat_xyzw_to_matrix(first_row)) < 1e-6
    np.testing.assert_allclose(trajectory.T_world_device[0, :3, 3], [0.000292, -0.006405, 0.000467])


def test_mps_sample_hand_tracking_v1_and_v2_read_the_same_hands() -> None:
    v1, v2 = read_hand_tracking(SAMPLE_HANDS_V1), read_hand_tracking(SAMPLE_HANDS_V2)
    assert len(v2.timestamps_ns) == 8
    np.testing.assert_array_equal(v1.timestamps_ns, v2.timestamps_ns)
    np.testing.assert_array_equal(v1.confidence, v2.confidence)
    np.testing.assert_array_equal(v1.landmarks_device, v2.landmarks_device)
    assert v2.confidence[0, 1] == -1 and np.isnan(v2.landmarks_device[0, 1]).all()
    np.testing.assert_allclose(v2.landmarks_device[0, 0, WRIST], [0.187311, -0.188174, 0.247045])
    size = np.linalg.norm(v2.landmarks_device[0, 0, WRIST] - v2.landmarks_device[0, 0, INDEX_MCP])
    assert 0.05 < size < 0.15


def test_vrs_recording_has_eight_rgb_frames_with_timestamps_and_calibration(
    aria_upload: Path,
) -> None:
    recording = open_recording(aria_upload / "recording.vrs")
    assert isinstance(recording, AriaRecording)
    np.testing.assert_array_equal(recording.frame_timestamps_ns, RECORDING_VRS_TIMESTAMPS_NS)
    meta = recording.metadata
    assert (meta.kind, meta.num_frames, meta.width, meta.height, meta.fps) == (
        "aria",
        8,
        1408,
        1408,
        20.0,
    )
    assert meta.device == "1WM093701M1276" and not meta.synthetic
    frames = list(recording.iter_frames())
    assert [f.index for f in frames] == list(range(8))
    assert [f.timestamp_ns for f in frames] == RECORDING_VRS_TIMESTAMPS_NS.tolist()
    assert all(f.image.shape == (1408, 1408, 3) and f.image.dtype == np.uint8 for f in frames)
    assert frames[3].image.std() > 5  # a real picture, not a blank buffer
    # The VRS calibration equals the factory JSON rescaled to the stream's 1408 pixels.
    factory = calibration.device_calibration_from_json_string(DEVICE_CALIBRATION.read_text())
    camera = recording.rgb_calibration
    assert list(camera.get_image_size()) == [1408, 1408]
    np.testing.assert_allclose(camera.get_focal_lengths(), [607.013, 607.013], atol=1e-3)
    np.testing.assert_allclose(
        recording.T_device_rgb,
        factory.get_camera_calib("camera-rgb").get_transform_device_camera().to_matrix(),
        atol=1e-9,
    )


def test_open_recording_accepts_the_vrs_its_mps_folder_or_their_folder(aria_upload: Path) -> None:
    for path in (aria_upload, aria_upload / "recording.vrs", aria_upload / "mps_recording_vrs"):
        recording = open_recording(path)
        assert recording.metadata.num_frames == 8


# --- writers -------------------------------------------------------------------------------------
def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return make_T(
        quat_xyzw_to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True)), rng.normal(size=(n, 3))
    )


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 40))
def test_trajectory_writer_round_trips_through_projectaria(
    tmp_path_factory: pytest.TempPathFactory, seed: int, n: int
) -> None:
    rng = np.random.default_rng(seed)
    t_us = np.cumsum(rng.integers(1, 5000, size=n)).astype(np.int64) + 10**9
    T = _random_poses(rng, n)
    path = tmp_path_factory.mktemp("traj") / "closed_loop_trajectory.csv"
    write_closed_loop_trajectory(path, t_us, T, utc_offset_ns=5, quality_score=0.5)
    assert _header(path) == TRAJECTORY_COLUMNS
    poses = mps.read_closed_loop_trajectory(str(path))
    assert len(poses) == n
    read = np.stack([p.transform_world_device.to_matrix() for p in poses])
    np.testing.assert_allclose(read[:, :3, 3], T[:, :3, 3], atol=1e-6)  # %.6f metres
    assert rotation_angle(read[:, :3, :3], T[:, :3, :3]).max() < 1e-7
    # Our reader takes the values from the checked table: the same numbers projectaria parses.
    np.testing.assert_allclose(read_trajectory(path).T_world_device, read, atol=1e-12)
    assert [p.tracking_timestamp.total_seconds() * 1e6 for p in poses] == pytest.approx(t_us)
    assert poses[0].utc_timestamp.total_seconds() * 1e9 == pytest.approx(5 + t_us[0] * 1000)
    assert poses[0].quality_score == 0.5
    np.testing.assert_allclose(poses[0].gravity_world, [0, 0, -9.81])


def test_trajectory_writer_velocities_follow_the_poses(tmp_path: Path) -> None:
    t_us = np.arange(0, 100_000, 1000, dtype=np.int64)  # 1 kHz for 0.1 s
    T = make_T(np.repeat(np.eye(3)[None], len(t_us), 0), np.outer(t_us * 1e-6, [0.5, 0, 0]))
    write_closed_loop_trajectory(tmp_path / "t.csv", t_us, T)
    poses = mps.read_closed_loop_trajectory(str(tmp_path / "t.csv"))
    np.testing.assert_allclose(poses[50].device_linear_velocity_device, [0.5, 0, 0], atol=1e-6)
    np.testing.assert_allclose(poses[50].angular_velocity_device, [0, 0, 0], atol=1e-6)


def test_hand_writer_round_trips_the_real_sample_through_projectaria(tmp_path: Path) -> None:
    sample = read_hand_tracking(SAMPLE_HANDS_V2)
    path = tmp_path / "hand_tracking_results.csv"
    write_hand_tracking_results(
        path, sample.timestamps_ns // 1000, sample.landmarks_device, sample.confidence
    )
    assert _header(path) == HAND_TRACKING_V2_COLUMNS
    results = mps.hand_tracking.read_hand_tracking_results(str(path))
    again = read_hand_tracking(path)
    np.testing.assert_array_equal(again.timestamps_ns, sample.timestamps_ns)
    np.testing.assert_array_equal(again.confidence, sample.confidence)
    np.testing.assert_array_equal(again.landmarks_device, sample.landmarks_device)
    assert results[0].right_hand is None and results[1].right_hand is not None
    # Untracked hands are written as MPS writes them: -1, zeros, identity wrist pose.
    row = next(csv.DictReader(path.open()))
    assert row["right_tracking_confidence"] == "-1" and row["tx_right_landmark_3_device"] == "0"
    assert row["qw_right_device_wrist"] == "1" and row["nx_right_palm_device"] == "0"


def test_hand_writer_derives_wrist_pose_and_normals_like_mps() -> None:
    results = mps.hand_tracking.read_hand_tracking_results(str(SAMPLE_HANDS_V2))
    for result in results:
        for side, hand in (("left", result.left_hand), ("right", result.right_hand)):
            if hand is None:
                continue
            landmarks = np.asarray(hand.landmark_positions_device)
            palm_n, wrist_n, T_device_wrist = hand_wrist_frames(landmarks, side)
            normals = hand.wrist_and_palm_normal_device
            assert np.degrees(np.arccos(palm_n @ normals.palm_normal_device)) < 20
            assert np.degrees(np.arccos(wrist_n @ normals.wrist_normal_device)) < 20
            mps_T = hand.transform_device_wrist.to_matrix()
            np.testing.assert_allclose(T_device_wrist[:3, 3], mps_T[:3, 3], atol=1e-6)
            assert np.degrees(rotation_angle(T_device_wrist[:3, :3], mps_T[:3, :3])) < 20


def test_online_calibration_writer_is_read_by_projectaria(tmp_path: Path) -> None:
    path = tmp_path / "online_calibration.jsonl"
    write_online_calibration(path, np.array([1_000, 101_000]), DEVICE_CALIBRATION.read_text())
    records = mps.read_online_calibration(str(path))
    assert [r.tracking_timestamp.total_seconds() for r in records] == [0.001, 0.101]
    labels = [c.get_label() for c in records[0].camera_calibs]
    assert labels == ["camera-slam-left", "camera-slam-right", "camera-rgb"]
    rgb = records[1].get_camera_calib("camera-rgb")
    np.testing.assert_allclose(rgb.get_focal_lengths(), [1214.026, 1214.026], atol=1e-3)


# --- hand interpolation --------------------------------------------------------------------------
def _static_trajectory(t0_ns: int, t1_ns: int, offset: np.ndarray) -> Trajectory:
    T = make_T(np.repeat(np.eye(3)[None], 2, 0), np.repeat(offset[None], 2, 0))
    return Trajectory(timestamps_ns=np.array([t0_ns, t1_ns], np.int64), T_world_device=T)


def _hand_rows(times_ms: list[int], tracked: list[bool]) -> HandTrack:
    """Right hand rows whose wrist x coordinate equals the row time in metres / 1000."""
    n = len(times_ms)
    landmarks = np.full((n, 2, 21, 3), np.nan)
    confidence = np.full((n, 2), -1.0)
    for i, (t, ok) in enumerate(zip(times_ms, tracked, strict=True)):
        if ok:
            landmarks[i, 1] = 0.0
            landmarks[i, 1, :, 0] = t / 1000
            confidence[i, 1] = 0.5 + t / 1000
    return HandTrack(np.array(times_ms, np.int64) * 1_000_000, landmarks, confidence)


def test_hands_interpolate_by_timestamp_and_lift_to_world() -> None:
    # Irregular rows: matching by row index would put row 2 (t = 40 ms) at the third frame.
    track = _hand_rows([0, 30, 40, 100], [True, True, True, True])
    offset = np.array([1.0, 2.0, 3.0])
    trajectory = _static_trajectory(0, 200_000_000, offset)
    query_ns = np.array([0, 15, 35, 70, 100], np.int64) * 1_000_000
    hands = interpolate_hands(track, trajectory, query_ns)
    assert hands.valid[:, 1].all() and not hands.valid[:, 0].any()
    np.testing.assert_allclose(
        hands.landmarks_world[:, 1, WRIST, 0] - 1.0, [0, 0.015, 0.035, 0.07, 0.1]
    )
    np.testing.assert_allclose(hands.landmarks_world[:, 1, WRIST, 1:], np.tile([2.0, 3.0], (5, 1)))
    np.testing.assert_allclose(hands.confidence[:, 1], 0.5 + query_ns * 1e-9)
    assert (hands.confidence[:, 0] == -1).all() and np.isnan(hands.landmarks_world[:, 0]).all()


def test_hands_are_invalid_across_a_gap_longer_than_100_ms() -> None:
    # Tracked at 0 and 150 ms (the row at 60 ms is untracked): a 150 ms gap.
    track = _hand_rows([0, 60, 150, 200], [True, False, True, True])
    trajectory = _static_trajectory(0, 300_000_000, np.zeros(3))
    query_ns = np.array([0, 30, 60, 149, 150, 175, 250], np.int64) * 1_000_000
    hands = interpolate_hands(track, trajectory, query_ns)
    assert hands.valid[:, 1].tolist() == [True, False, False, False, True, True, False]
    assert np.isnan(hands.landmarks_world[~hands.valid[:, 1], 1]).all()
    assert (hands.confidence[~hands.valid[:, 1], 1] == -1).all()


@settings(max_examples=30, deadline=None)
@given(
    steps_ms=st.lists(st.integers(1, 150), min_size=1, max_size=20),
    query_ms=st.lists(st.integers(-50, 3000), min_size=1, max_size=20),
)
def test_hand_validity_follows_the_bracketing_gap(steps_ms: list[int], query_ms: list[int]) -> None:
    times = np.cumsum([0, *steps_ms]).tolist()
    track = _hand_rows(times, [True] * len(times))
    trajectory = _static_trajectory(-(10**9), 10**10, np.zeros(3))
    query_ns = np.array(query_ms, np.int64) * 1_000_000
    hands = interpolate_hands(track, trajectory, query_ns)
    row_ns = track.timestamps_ns
    for q, valid, x in zip(
        query_ns, hands.valid[:, 1], hands.landmarks_world[:, 1, 0, 0], strict=True
    ):
        exact = q in row_ns
        inside = row_ns[0] <= q <= row_ns[-1]
        if inside and not exact:
            i = np.searchsorted(row_ns, q)
            expected = row_ns[i] - row_ns[i - 1] <= HAND_MAX_GAP_NS
        else:
            expected = exact
        assert valid == expected
        if valid:  # the wrist x coordinate encodes time: interpolation is exact in time
            assert x == pytest.approx(q * 1e-9, abs=1e-12)


# --- whole uploads -------------------------------------------------------------------------------
def _check_consistent_poses_and_hands(recording: AriaRecording | FramesRecording) -> None:
    t = recording.frame_timestamps_ns
    T_world_device = recording.T_world_device(t)
    np.testing.assert_allclose(recording.T_world_rgb(t), T_world_device @ recording.T_device_rgb)
    np.testing.assert_allclose(np.linalg.det(T_world_device[:, :3, :3]), 1.0, atol=1e-9)
    hands = recording.hands(t)
    assert hands.valid[:, 1].all() and not hands.valid[:, 0].any()
    # World landmarks brought back to the device frame keep a realistic hand size and sit
    # within arm's reach of the head.
    device = transform_points(np.linalg.inv(T_world_device)[:, None], hands.landmarks_world[:, 1])
    size = np.linalg.norm(device[:, WRIST] - device[:, INDEX_MCP], axis=-1)
    assert np.all((size > 0.09) & (size < 0.11))
    assert np.all(np.linalg.norm(device[:, WRIST], axis=-1) < 0.8)


def test_aria_upload_gives_consistent_frames_poses_and_hands(aria_upload: Path) -> None:
    recording = open_recording(aria_upload)
    _check_consistent_poses_and_hands(recording)


def test_frames_upload_streams_frames_with_a_rescaled_calibration(frames_upload: Path) -> None:
    recording = open_recording(frames_upload)
    assert isinstance(recording, FramesRecording)
    meta = recording.metadata
    assert (meta.kind, meta.num_frames, meta.width, meta.synthetic) == (
        "frames",
        FRAMES_COUNT,
        FRAMES_SIZE,
        True,
    )
    assert list(recording.rgb_calibration.get_image_size()) == [FRAMES_SIZE, FRAMES_SIZE]
    # Half the 1408-pixel VRS camera's focal length (Aria's rescale crops 2880 to 2816 first).
    np.testing.assert_allclose(
        recording.rgb_calibration.get_focal_lengths(), [607.013 / 2] * 2, rtol=1e-5
    )
    frames = list(recording.iter_frames(10, 13))
    assert [f.index for f in frames] == [10, 11, 12]
    assert [f.timestamp_ns for f in frames] == recording.frame_timestamps_ns[10:13].tolist()
    expected = list(_frames_images(13, FRAMES_SIZE))[10:13]
    for frame, image in zip(frames, expected, strict=True):
        assert np.abs(frame.image.astype(int) - image).mean() < 3  # H.264 at crf 18
    _check_consistent_poses_and_hands(recording)
