"""Preprocessing: the decode stage on real and frames recordings, and the cached flow end to end."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId
from projectaria_tools.core import calibration
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from flows.cli import app
from flows.preprocess import preprocess
from schemas.errors import HumanEgoError, NotFoundError
from schemas.geometry import invert_T, make_T
from schemas.task_specs import SERVE_BREAD
from storage.datasets import open_dataset, register_dataset, registered_datasets
from storage.registry import Registry
from tasks import pipeline
from tasks.dataset import (
    RowParams,
    SplitParams,
    episode_rows,
    latch_recording,
    split_recordings,
)
from tasks.decode import (
    DecodedRecording,
    DecodeParams,
    FrameArrays,
    PinholeCamera,
    build_undistorter,
    pinhole_camera,
    policy_calibration,
    write_decoded,
)
from tasks.pipeline import PreprocessParams
from tasks.recordings import open_recording
from tasks.retarget import RetargetParams, RetargetResult
from tests.fixtures.recordings import DEVICE_CALIBRATION, RECORDING_VRS_TIMESTAMPS_NS
from tests.fixtures.registry import register_frames_recording
from tests.fixtures.synthetic import FAST_PARAMS, SYNTHETIC_SEED


def _rgb_calibration(size: int) -> calibration.CameraCalibration:
    device = calibration.device_calibration_from_json_string(DEVICE_CALIBRATION.read_text())
    camera = device.get_camera_calib("camera-rgb")
    return calibration.rescale_camera_calibration(
        camera, np.array([size, size], np.int32), device.get_device_version()
    )


def _blob_centroid(image: np.ndarray) -> np.ndarray:
    weights = image.astype(np.float64)
    weights[weights < 0.2 * weights.max()] = 0.0
    v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return np.array([(u * weights).sum(), (v * weights).sum()]) / weights.sum()


@pytest.mark.parametrize("size", [1408, 704])
def test_undistortion_puts_a_3d_point_where_the_pinhole_calibration_projects_it(size):
    source = _rgb_calibration(size)
    target = policy_calibration(source, DecodeParams())
    undistort = build_undistorter(source, target)
    T_source_target = (
        source.get_transform_device_camera().inverse() @ target.get_transform_device_camera()
    ).to_matrix()
    for p_target in ([0.0, 0.0, 1.0], [0.35, -0.2, 1.0], [-0.6, 0.4, 1.0], [0.8, 0.55, 1.2]):
        p_target = np.asarray(p_target)
        expected = target.project(p_target)
        p_source = T_source_target[:3, :3] @ p_target + T_source_target[:3, 3]
        u, v = source.project(p_source)
        # A small Gaussian spot around the source pixel, in the stored (unrotated) image.
        yy, xx = np.mgrid[0:size, 0:size]
        sigma = size / 200
        spot = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2))
        stored = np.repeat((255 * spot).astype(np.uint8)[..., None], 3, axis=-1)
        out = undistort(stored)[..., 0]
        assert out.shape == (240, 320)
        np.testing.assert_allclose(_blob_centroid(out), expected, atol=1.0)


def test_policy_camera_is_upright_pinhole_at_policy_resolution():
    camera = pinhole_camera(policy_calibration(_rgb_calibration(1408), DecodeParams()))
    assert (camera.width, camera.height) == (320, 240)
    assert camera.fx == pytest.approx(160.0) and camera.fy == pytest.approx(160.0)
    assert (camera.cx, camera.cy) == pytest.approx((159.5, 119.5))


def test_decode_of_the_real_vrs_recording(aria_upload, tmp_path):
    recording = open_recording(aria_upload)
    decoded = write_decoded(recording, DecodeParams(), tmp_path)
    arrays = decoded.arrays
    np.testing.assert_array_equal(arrays.timestamps_ns, RECORDING_VRS_TIMESTAMPS_NS)
    assert decoded.num_frames == 8
    # The fixture tracks the right hand only; hands are matched by time, not by row.
    assert arrays.valid[:, 1].all() and not arrays.valid[:, 0].any()
    np.testing.assert_allclose(
        arrays.landmarks_world, recording.hands(arrays.timestamps_ns).landmarks_world
    )
    np.testing.assert_allclose(arrays.T_world_rgb, recording.T_world_rgb(arrays.timestamps_ns))
    # The policy camera differs from the stored RGB camera by a quarter turn about the optical
    # axis only.
    T_rgb_camera = invert_T(arrays.T_world_rgb) @ arrays.T_world_camera
    np.testing.assert_allclose(T_rgb_camera[:, :3, 3], 0.0, atol=1e-9)
    np.testing.assert_allclose(T_rgb_camera[:, :3, 2], [[0, 0, 1]] * 8, atol=1e-9)
    images = list(decoded.iter_images(2, 5))
    assert len(images) == 3 and images[0].shape == (240, 320, 3)
    assert images[0].mean() > 20  # a real, lit bedroom, not black


def test_decode_streams_a_frames_recording_and_reads_ranges_back(frames_upload, tmp_path):
    recording = open_recording(frames_upload)
    write_decoded(recording, DecodeParams(), tmp_path)
    decoded = DecodedRecording(tmp_path)
    assert decoded.num_frames == 60
    jpegs = list(decoded.iter_jpeg())
    assert list(decoded.iter_jpeg(31, 35)) == jpegs[31:35]  # across a row-group boundary
    assert list(decoded.iter_jpeg(58, 100)) == jpegs[58:]
    assert decoded.camera.intrinsics == pytest.approx((160.0, 160.0, 159.5, 119.5))


# --- rows: REF, tokens, actions -----------------------------------------------------------------


def _random_T(rng: np.random.Generator) -> np.ndarray:
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-2, 2, 3))


def _rows_inputs(rng: np.random.Generator, n: int = 40):
    """Decoded arrays, a right gripper that closes near the croissant, and the sweep poses."""
    T_world_camera = np.stack([_random_T(rng) for _ in range(n)])
    camera = PinholeCamera(320, 240, 160.0, 160.0, 159.5, 119.5, np.eye(4))
    arrays = FrameArrays(
        frame_index=np.arange(n),
        timestamps_ns=np.arange(n) * 33_333_333,
        T_world_device=T_world_camera,
        T_world_rgb=T_world_camera,
        T_world_camera=T_world_camera,
        landmarks_world=np.zeros((n, 2, 21, 3)),
        confidence=np.ones((n, 2)),
        valid=np.ones((n, 2), bool),
    )
    croissant, plate = _random_T(rng), _random_T(rng)
    T_world_ee = np.stack(
        [np.stack([_random_T(rng), croissant @ _random_T(rng)]) for _ in range(n)]
    )
    T_world_ee[:, 1, :3, 3] = croissant[:3, 3] + rng.normal(0, 0.01, (n, 3))  # near the anchor
    closed = np.zeros((n, 2), bool)
    closed[n // 3 :, 1] = True
    gripper = RetargetResult(
        T_world_ee=T_world_ee,
        grasp=np.where(closed, 0.1, 0.9),
        grasp_closed=closed,
        valid=np.ones((n, 2), bool),
    )
    return arrays, camera, gripper, np.stack([croissant, plate])


def _moved(T: np.ndarray, arrays: FrameArrays, gripper: RetargetResult, objects: np.ndarray):
    lm = np.einsum("ij,...j->...i", T[:3, :3], arrays.landmarks_world) + T[:3, 3]
    moved = FrameArrays(
        **{
            **{f: getattr(arrays, f) for f in arrays.__dataclass_fields__},
            "T_world_device": T @ arrays.T_world_device,
            "T_world_rgb": T @ arrays.T_world_rgb,
            "T_world_camera": T @ arrays.T_world_camera,
            "landmarks_world": lm,
        }
    )
    grip = RetargetResult(
        T_world_ee=T @ gripper.T_world_ee,
        grasp=gripper.grasp,
        grasp_closed=gripper.grasp_closed,
        valid=gripper.valid,
    )
    return moved, grip, T @ objects


def _rows(arrays, camera, gripper, objects, first=3, last=35):
    latched, anchors = latch_recording(first, gripper, objects, SERVE_BREAD, RowParams())
    return episode_rows(first, last, arrays, camera, gripper, latched, anchors, SERVE_BREAD)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_moving_the_whole_recording_leaves_every_row_unchanged(seed):
    rng = np.random.default_rng(seed)
    arrays, camera, gripper, objects = _rows_inputs(rng)
    moved = _moved(_random_T(rng), arrays, gripper, objects)
    a, b = _rows(arrays, camera, gripper, objects), _rows(*moved[:1], camera, *moved[1:])
    # REF moves with the world, so tokens (hand-entity blocks included), actions and object
    # poses are all invariant.
    np.testing.assert_allclose(a.ict, b.ict, atol=1e-6)
    np.testing.assert_array_equal(a.ict_mask, b.ict_mask)
    np.testing.assert_allclose(a.action, b.action, atol=1e-6)
    np.testing.assert_allclose(a.object_poses, b.object_poses, atol=1e-6)


def test_rows_of_a_single_arm_task_mask_the_unused_arm_and_latch_the_anchor():
    arrays, camera, gripper, objects = _rows_inputs(np.random.default_rng(0))
    # The gripper jitters 1 cm a frame; at the onset it rests (latching's rest rule).
    gripper.T_world_ee[40 // 3, 1, :3, 3] = gripper.T_world_ee[40 // 3 - 1, 1, :3, 3]
    rows = _rows(arrays, camera, gripper, objects)
    assert rows.length == 33
    assert not rows.action_mask[:, :10].any() and rows.action_mask[:, 10:].all()  # right only
    assert not rows.ict_mask[:, 0].any() and rows.ict_mask[:, 1:4].all()
    np.testing.assert_allclose(rows.T_world_ref, arrays.T_world_camera[3])
    # From grasp onset (frame 40 // 3 = 13) the croissant keeps its pose relative to the gripper.
    onset = 13 - 3
    T_ee_obj = invert_T(rows.T_ref_ee[onset:, 1]) @ rows.T_ref_objects[onset:, 0]
    np.testing.assert_allclose(T_ee_obj, np.broadcast_to(T_ee_obj[0], T_ee_obj.shape), atol=1e-9)
    np.testing.assert_allclose(rows.T_ref_objects[:, 1], rows.T_ref_objects[:1, 1].repeat(33, 0))


def test_split_by_recording_is_deterministic_and_has_a_validation_recording():
    ids = [f"{i:064x}" for i in range(5)]
    split = split_recordings(ids, SplitParams())
    assert split == split_recordings(list(reversed(ids)), SplitParams())
    assert "val" in split.values() and "train" in split.values()
    assert split_recordings(ids[:1], SplitParams()) == {ids[0]: "train"}
    assert set(split_recordings(ids[:2], SplitParams()).values()) == {"train", "val"}
    more = split_recordings([*ids, *(f"{i:064x}" for i in range(5, 40))], SplitParams())
    assert all(more[i] == split[i] for i in ids[1:]) or sum(s == "val" for s in split.values()) == 1


# --- the flow -----------------------------------------------------------------------------------


def _task_states(flow_state, expected_runs: int) -> dict[str, list[str]]:
    """Stage name -> the state names of its task runs in one flow run.

    Task run states reach the API through events, a moment after the flow returns: poll.
    """
    flow_run_id = flow_state.state_details.flow_run_id
    deadline = time.monotonic() + 30
    with get_client(sync_client=True) as client:
        while True:
            runs = client.read_task_runs(
                flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id]))
            )
            settled = all(r.state_name not in (None, "Running") for r in runs)
            if (len(runs) == expected_runs and settled) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
    states: dict[str, list[str]] = {}
    for run in runs:
        states.setdefault(run.name.rsplit("-", 1)[0], []).append(run.state_name)
    return states


def test_flow_reports_a_recording_without_manipulation_and_builds_nothing(
    prefect_harness, data_settings, frames_upload
):
    recording_id = register_frames_recording(data_settings, frames_upload)
    summary = preprocess(task="serve_bread")
    assert summary.dataset_id is None
    assert summary.failures == {
        recording_id: "phases: no manipulation phase (no MANIP or FINISHED frames)"
    }


def test_flow_refuses_a_task_without_recordings(prefect_harness, data_settings):
    with pytest.raises(NotFoundError, match="task 'serve_bread': no accepted recordings"):
        preprocess(task="serve_bread")


def test_flow_needs_exactly_one_of_task_and_recording(prefect_harness, data_settings):
    with pytest.raises(HumanEgoError, match="exactly one of --task or --recording"):
        preprocess(task="serve_bread", recording_ids=["abc"])


def test_a_killed_run_resumes_from_the_finished_artefacts(
    prefect_harness, data_settings, frames_upload, monkeypatch
):
    recording_id = register_frames_recording(data_settings, frames_upload)
    # A run killed after decode: its artefact is complete, no Prefect record was written.
    pipeline.decode_task.fn(recording_id, str(frames_upload), DecodeParams())

    def decode_again(*args, **kwargs):
        raise AssertionError("decode ran again")

    monkeypatch.setattr(pipeline, "write_decoded", decode_again)
    summary = preprocess(task="serve_bread")
    assert summary.failures[recording_id].startswith("phases:")  # got past decode


@pytest.fixture(scope="session")
def minute_long_upload(synthetic_uploads) -> Path:
    """A Serve Bread demonstration of about 60 s: the default script with a 40 s final hold."""
    demo = FAST_PARAMS.demo
    timeline = demo.timeline.model_copy(update={"hold_s": (40.0, 41.0)})
    params = FAST_PARAMS.model_copy(update={"demo": demo.model_copy(update={"timeline": timeline})})
    return synthetic_uploads(1, seed=SYNTHETIC_SEED, params=params)[0]


@pytest.mark.slow
def test_flow_second_run_is_all_cache_hits_and_a_retarget_change_reruns_only_later_stages(
    prefect_harness, data_settings, minute_long_upload, frames_upload
):
    assert open_recording(minute_long_upload).metadata.duration_s > 55
    good = register_frames_recording(data_settings, minute_long_upload)
    bad = register_frames_recording(data_settings, frames_upload)

    start = time.perf_counter()
    first = preprocess(task="serve_bread", return_state=True)
    first_s = time.perf_counter() - start
    summary = first.result()
    assert summary.recordings == [good] and set(summary.failures) == {bad}
    dataset = open_dataset(summary.dataset_path)
    assert dataset.info.num_frames == summary.frames > 0
    assert (dataset.path / "frames").is_dir()

    start = time.perf_counter()
    second = preprocess(task="serve_bread", return_state=True)
    second_s = time.perf_counter() - start
    assert second.result().dataset_id == summary.dataset_id
    states = _task_states(second, expected_runs=13)
    # Everything that completed before is a cache hit; only the failing recording's phases
    # run again (failures are not cached) and its later stages wait for it.
    assert not any("Completed" in runs for runs in states.values()), states
    for stage in ("decode", "phases", "retarget", "objects", "rows", "visual", "dataset"):
        assert "Cached" in states[stage], (stage, states[stage])
    assert states["phases"].count("Failed") == 1
    assert second_s < 0.05 * first_s, (first_s, second_s)

    changed = PreprocessParams(retarget=RetargetParams(d_max_m=0.09))
    third = preprocess(task="serve_bread", params=changed, return_state=True)
    states = _task_states(third, expected_runs=13)
    assert set(states["decode"]) == {"Cached"}
    assert states["phases"] == ["Cached", "Failed"] or states["phases"] == ["Failed", "Cached"]
    assert states["objects"].count("Cached") == 1 and "Completed" not in states["objects"]
    assert set(states["retarget"]) == {"Completed"}
    assert states["rows"].count("Completed") == 1 and states["visual"].count("Completed") == 1
    assert states["dataset"] == ["Completed"]
    assert third.result().dataset_id != summary.dataset_id
    with Registry.from_settings(data_settings) as registry:
        assert len(registered_datasets(registry, task="serve_bread")) == 2


# --- the command line ---------------------------------------------------------------------------


def test_cli_preprocess_prints_each_left_out_recording_on_one_line(
    prefect_harness, data_settings, frames_upload
):
    recording_id = register_frames_recording(data_settings, frames_upload)
    result = CliRunner().invoke(app, ["preprocess", "--task", "serve_bread"])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert f"error: recording {recording_id}: phases: no manipulation phase" in lines[0]
    assert lines[-1] == "no dataset: all 1 recording(s) failed"


def test_cli_preprocess_of_an_unknown_recording_is_one_error_line(prefect_harness, data_settings):
    result = CliRunner().invoke(app, ["preprocess", "--recording", "nope"])
    assert result.exit_code == 1
    assert result.stderr.strip() == "error: recording 'nope': not in the registry"


def test_cli_datasets_lists_registered_datasets_as_json(data_settings, tmp_path):
    from tests.test_datasets import _write

    path, _ = _write(tmp_path)
    with Registry.from_settings(data_settings) as registry:
        register_dataset(registry, open_dataset(path))
    result = CliRunner().invoke(app, ["datasets", "--json"])
    assert result.exit_code == 0
    rows = json.loads(result.stdout)
    assert [(r["id"], r["task"], r["episodes"], r["frames"]) for r in rows] == [
        ("ds-1", "serve_bread", 2, 160)
    ]
    assert set(rows[0]) >= {"id", "task", "path", "episodes", "frames", "created_at"}
