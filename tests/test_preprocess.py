"""Preprocessing: the decode stage on real and frames recordings, and the cached flow end to end."""

from __future__ import annotations

import numpy as np
import pytest
from projectaria_tools.core import calibration

from schemas.geometry import invert_T
from tasks.decode import (
    DecodedRecording,
    DecodeParams,
    build_undistorter,
    pinhole_camera,
    policy_calibration,
    write_decoded,
)
from tasks.recordings import open_recording
from tests.fixtures.recordings import DEVICE_CALIBRATION, RECORDING_VRS_TIMESTAMPS_NS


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
