"""Synthetic demonstrations (issue 3): real formats, ground truth that matches the pixels,
the Serve Bread script's physics, determinism, and the paper's timeline."""

from __future__ import annotations

import hashlib
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from projectaria_tools.core import calibration, mps
from pydantic import ValidationError
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from schemas.constants import INDEX_TIP, PALM_CENTER, THUMB_TIP
from schemas.geometry import invert_T, make_T, rotation_angle, transform_points
from schemas.task_specs import SERVE_BREAD
from sim_eval.demonstration import (
    OBJECT_SWEEP,
    SWEEP_BASELINE_MARGIN,
    DemoParams,
    HandParams,
    TimelineParams,
    _min_jerk,
)
from sim_eval.env import EnvParams
from sim_eval.fisheye import DEFAULT_CALIBRATION_JSON, T_device_rgb, fisheye_warp, rgb_calibration
from sim_eval.ground_truth import read_ground_truth, render_ground_truth
from sim_eval.human import SKELETON_BONES, hand_landmarks_local, landmarks_world
from sim_eval.scenes import TABLE_SIZE_XY, TABLE_THICKNESS, SceneCondition
from sim_eval.synth import SynthParams, _episode_seed, _in_view, generate_uploads
from sim_eval.tasks import get_task
from tasks.ingest import is_complete, uploads_in
from tasks.objects import select_sweep_frames
from tasks.phases import detect_phases
from tasks.recordings import open_recording
from tasks.recordings.validate import validate_recording
from tasks.retarget import RetargetParams, grasp_from_landmarks
from tests.fixtures.synthetic import FAST_PARAMS

SERVE = get_task("serve_bread")

DILATE = np.ones((5, 5), np.uint8)  # 2 px of tolerance around a mask


def _projected(camera, T_world_rgb: np.ndarray, points_world: np.ndarray) -> list:
    """Integer pixels (or None) of world points seen from one camera pose."""
    out = []
    for p in transform_points(invert_T(T_world_rgb), points_world):
        uv = camera.project(p) if p[2] > 0.02 else None
        out.append(None if uv is None else np.round(uv).astype(int))
    return out


def test_projectaria_readers_read_every_generated_file(synthetic_upload: Path) -> None:
    gt = read_ground_truth(synthetic_upload)
    num_frames = len(gt.table)
    duration_s = (gt.array("timestamp_ns")[-1] - gt.array("timestamp_ns")[0]) * 1e-9
    trajectory = mps.read_closed_loop_trajectory(
        str(synthetic_upload / "mps/slam/closed_loop_trajectory.csv")
    )
    # 1 kHz over the frames plus 50 ms either side.
    assert abs(len(trajectory) - (duration_s + 0.1) * 1000) <= 2
    assert all(p.quality_score == 1.0 for p in trajectory[:10])
    hands = mps.hand_tracking.read_hand_tracking_results(
        str(synthetic_upload / "mps/hand_tracking/hand_tracking_results.csv")
    )
    assert abs(len(hands) - duration_s * 30) <= 2  # one row per 30 Hz SLAM frame
    assert any(h.right_hand is None for h in hands) and any(h.right_hand for h in hands)
    assert all(h.left_hand is None for h in hands)
    device = calibration.device_calibration_from_json_string(
        (synthetic_upload / "device_calibration.json").read_text()
    )
    assert device.get_camera_calib("camera-rgb").get_model_name().name == "FISHEYE624"
    rows = (synthetic_upload / "rgb_timestamps.csv").read_text().splitlines()
    assert len(rows) == num_frames + 1
    with av.open(str(synthetic_upload / "rgb.mp4")) as container:
        assert sum(1 for _ in container.decode(video=0)) == num_frames
    capture = cv2.VideoCapture(str(synthetic_upload / "rgb.mp4"))
    ok, image = capture.read()
    assert ok and image.shape == (704, 704, 3)
    capture.release()


def test_ingest_validation_accepts_the_upload(synthetic_upload: Path) -> None:
    summary = validate_recording(synthetic_upload, "serve_bread")
    assert summary.synthetic and summary.width == summary.height == 704
    assert summary.tracked_hand_fraction["right"] > 0.7
    assert summary.tracked_hand_fraction["left"] == 0.0
    assert (synthetic_upload.parent / f"{synthetic_upload.name}.done").exists()
    # Ingest discovery sees one complete frames upload in <inbox>/serve_bread/.
    (upload,) = uploads_in(synthetic_upload.parent, "serve_bread")
    assert (upload.name, upload.kind) == (synthetic_upload.name, "frames")
    assert is_complete(upload, quiet_s=1e9)


def test_ground_truth_projects_onto_rendered_hand_and_objects(synthetic_upload: Path) -> None:
    """Through the WRITTEN calibration and trajectory (noise and drift included)."""
    recording = open_recording(synthetic_upload)
    camera = recording.rgb_calibration
    T_world_rgb = recording.T_world_rgb(recording.frame_timestamps_ns)
    gt = read_ground_truth(synthetic_upload)
    in_view = gt.array("right_in_view")
    frames = np.flatnonzero(in_view)[::8]
    images = render_ground_truth(synthetic_upload, frames)
    ids = images.segment_ids
    landmarks = gt.array("right_landmarks_world")
    hand_ok = []
    objects_ok = {o.name: [] for o in gt.layout.objects}
    for j, k in enumerate(frames):
        seg = images.segmentation[j]
        hand = cv2.dilate((seg == ids["right_hand"]).astype(np.uint8), DILATE) > 0
        hits = [
            hand[v, u]
            for u, v in filter(
                lambda x: x is not None, _projected(camera, T_world_rgb[k], landmarks[k])
            )
        ]
        hand_ok.append(len(hits) > 0 and np.mean(hits) >= 0.9)
        for name in objects_ok:
            if not gt.array(f"{name}_in_view")[k]:
                continue
            (uv,) = _projected(camera, T_world_rgb[k], gt.array(f"{name}_T_world")[k, None, :3, 3])
            # The centre lies on the object, or on whatever occludes it (hand, the other object).
            seen = cv2.dilate((seg == ids[name]).astype(np.uint8), DILATE) > 0
            occluded = seg > 0
            objects_ok[name].append(
                uv is not None and bool(seen[uv[1], uv[0]] or occluded[uv[1], uv[0]])
            )
    assert len(hand_ok) >= 20
    assert np.mean(hand_ok) >= 0.95
    for name, ok in objects_ok.items():
        assert len(ok) >= 20 and np.mean(ok) >= 0.95, name


def test_hand_free_render_shows_the_scene_without_the_human(synthetic_upload: Path) -> None:
    gt = read_ground_truth(synthetic_upload)
    k = int(np.flatnonzero(gt.array("right_in_view"))[len(gt.table) // 4])
    images = render_ground_truth(synthetic_upload, [k])
    again = render_ground_truth(synthetic_upload, [k])
    assert np.array_equal(images.segmentation, again.segmentation)  # deterministic
    hand = images.segmentation[0] == images.segment_ids["right_hand"]
    assert hand.sum() > 500
    frame = next(open_recording(synthetic_upload).iter_frames(k, k + 1)).image
    skin = np.array([222, 168, 140])
    # Where the hand was, the recorded frame shows skin and the hand-free render does not.
    assert (
        np.abs(frame[hand].astype(int) - skin).sum(-1).mean()
        < np.abs(images.rgb_without_human[0][hand].astype(int) - skin).sum(-1).mean()
    )


def test_croissant_moves_only_while_pinched_and_ends_on_plate() -> None:
    for seed in range(12):
        rng = np.random.default_rng(seed)
        layout = SERVE.sample_layout(rng)
        demo = SERVE.script(layout, rng)
        t = np.arange(0.0, demo.duration_s, 1 / 30)
        poses = demo.object_poses(t)
        croissant, plate = poses["croissant"], poses["plate"]
        moved = np.r_[False, np.linalg.norm(np.diff(croissant[:, :3, 3], axis=0), axis=-1) > 1e-9]
        # arccos resolves angles of identical rotations to about 3e-8 rad, not to 0
        moved |= np.r_[False, rotation_angle(croissant[1:, :3, :3], croissant[:-1, :3, :3]) > 1e-6]
        grasped = demo.grasped(t)
        assert not (moved & ~grasped & ~np.r_[False, grasped[:-1]]).any(), seed
        assert moved.any()
        assert np.allclose(plate, plate[0])
        end = croissant[-1, :3, 3] - plate[-1, :3, 3]
        radius = layout.object("plate").size_m[0] / 2
        assert np.linalg.norm(end[:2]) < radius - 0.05, seed  # well inside the rim
        assert 0.0 < end[2] < 0.04, seed  # resting on it, not floating or sunk


def test_layout_follows_serve_bread_randomisation() -> None:
    gaps, depth_diffs = [], []
    for seed in range(40):
        layout = SERVE.sample_layout(np.random.default_rng(seed))
        croissant, plate = layout.object("croissant").T, layout.object("plate").T
        assert croissant[0, 3] > plate[0, 3]  # plate left, bread right
        depth_diffs.append(abs(croissant[1, 3] - plate[1, 3]))
        gaps.append(croissant[0, 3] - plate[0, 3])
        assert croissant[2, 3] > layout.table_height_m
    assert min(depth_diffs) >= 0.03  # never colinear
    assert max(gaps) - min(gaps) > 0.3  # the 0-50 cm range is used
    heights = {
        round(SERVE.sample_layout(np.random.default_rng(s)).table_height_m, 3) for s in range(5)
    }
    assert len(heights) == 5


def test_timeline_has_sweep_static_manipulation_and_final_hold(synthetic_upload: Path) -> None:
    gt = read_ground_truth(synthetic_upload)
    phase = gt.array("phase")
    t_s = (gt.array("timestamp_ns") - gt.array("timestamp_ns")[0]) * 1e-9
    sweep = t_s[phase == "sweep"]
    assert 1.0 <= sweep[-1] - sweep[0] + 1 / 30 <= 2.1
    assert (phase == "hold").sum() >= 30
    assert phase[-1] == "hold" and phase[0] == "walk_in"
    T = gt.array("T_world_rgb")
    manip = phase == "manipulation"
    speed = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=-1) * 30
    angular = rotation_angle(T[1:, :3, :3], T[:-1, :3, :3]) * 30
    assert speed[manip[1:]].max() < 0.03 / 2 and angular[manip[1:]].max() < 0.15 / 2
    # The scene is static during the sweep: nothing but the camera moves.
    croissant = gt.array("croissant_T_world")
    assert np.allclose(croissant[phase == "sweep"], croissant[0])
    # Hand out of view while walking in: tracking reports -1 there.
    assert not gt.array("right_in_view")[phase == "walk_in"][:15].any()


def test_different_seeds_give_different_scenes_and_motions() -> None:
    demos = []
    for seed in (1, 2):
        rng = np.random.default_rng(seed)
        demos.append(SERVE.script(SERVE.sample_layout(rng), rng))
    a, b = demos
    assert a.layout != b.layout
    t = np.linspace(0.0, min(a.duration_s, b.duration_s), 50)
    assert np.abs(a.T_world_rgb(t) - b.T_world_rgb(t)).max() > 0.05
    assert np.abs(a.hand(t)[0] - b.hand(t)[0]).max() > 0.05


# A short episode (brisk hand, short walk and hold) in another condition: green table, dimmer
# light, distractors.
SHORT_PARAMS = FAST_PARAMS.model_copy(
    update={
        "condition": SceneCondition(table_texture="green", light_intensity=0.7, distractors=2),
        "demo": DemoParams(
            timeline=TimelineParams(walk_in_s=(1.0, 1.0), hold_s=(1.1, 1.1)),
            hand=HandParams(speed_scale=(2.5, 2.5), transport_speed_mps=(0.2, 0.2)),
        ),
    }
)


@pytest.fixture(scope="module")
def clean_upload(synthetic_uploads) -> Path:
    return synthetic_uploads(1, seed=3, clean=True, params=SHORT_PARAMS)[0]


def test_same_seed_gives_identical_files(clean_upload: Path, tmp_path: Path) -> None:
    (again,) = generate_uploads("serve_bread", 1, 3, tmp_path, clean=True, params=SHORT_PARAMS)

    def digests(folder: Path) -> dict[str, str]:
        return {
            str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*"))
            if p.is_file()
        }

    assert digests(clean_upload) == digests(again)


def test_clean_switch_turns_noise_off(clean_upload: Path) -> None:
    recording = open_recording(clean_upload)
    gt = read_ground_truth(clean_upload)
    assert gt.layout.condition.distractors == 2
    stamps = gt.array("timestamp_ns")
    assert np.allclose(recording.T_world_rgb(stamps), gt.array("T_world_rgb"), atol=2e-5)
    hands = recording.hands(stamps)
    tracked = hands.valid[:, 1] & gt.array("right_in_view")
    # Hand rows sit at SLAM times: interpolation to RGB times leaves only motion-sized error.
    error = np.linalg.norm(
        hands.landmarks_world[tracked, 1] - gt.array("right_landmarks_world")[tracked], axis=-1
    )
    assert np.median(error) < 0.002
    assert (hands.confidence[tracked, 1] == 1.0).all()


def test_phase_detector_sees_the_timeline(synthetic_upload: Path) -> None:
    """Appendix E.2 on the written MPS output: MANIP while manipulating, FINISHED at the end."""
    from tasks.phases import Mode, detect_phases

    recording = open_recording(synthetic_upload)
    stamps = recording.frame_timestamps_ns
    palm = recording.hands(stamps).landmarks_world[:, :, PALM_CENTER]
    modes = detect_phases(stamps, recording.T_world_device(stamps), palm).modes
    phase = read_ground_truth(synthetic_upload).array("phase")
    assert np.mean(modes[phase == "manipulation"] == Mode.MANIP) > 0.8
    assert np.mean(modes[phase == "hold"] == Mode.FINISHED) > 0.7
    assert not (modes[phase == "sweep"] == Mode.MANIP).any()
    assert not (modes[phase == "walk_in"] == Mode.MANIP).any()


def test_noise_model_drops_and_perturbs_hand_rows(synthetic_upload: Path) -> None:
    recording = open_recording(synthetic_upload)
    gt = read_ground_truth(synthetic_upload)
    stamps = gt.array("timestamp_ns")
    hands = recording.hands(stamps)
    both = hands.valid[:, 1] & gt.array("right_in_view")
    error = np.linalg.norm(
        hands.landmarks_world[both, 1] - gt.array("right_landmarks_world")[both], axis=-1
    )
    assert 0.002 < np.median(error) < 0.012  # a few millimetres
    confidence = hands.confidence[:, 1]
    assert (confidence[gt.array("right_in_view")] < 0).any()  # drops and gaps in view


def test_scene_colours_match_the_detector_hints(synthetic_upload: Path) -> None:
    """The HSV hints of SERVE_BREAD find their own object and little else."""
    gt = read_ground_truth(synthetic_upload)
    sweep = np.flatnonzero(gt.array("phase") == "sweep")
    k = int(sweep[len(sweep) // 2])
    frame = next(open_recording(synthetic_upload).iter_frames(k, k + 1)).image
    seg = render_ground_truth(synthetic_upload, [k]).segmentation[0]
    ids = gt.segment_ids
    hsv = cv2.cvtColor(frame, cv2.COLOR_RGB2HSV)
    for obj in SERVE_BREAD.objects:
        hint = obj.appearance
        mask = cv2.inRange(hsv, np.array(hint.hsv_low), np.array(hint.hsv_high)) > 0
        on_object = mask & (seg == ids[obj.name])
        assert on_object.sum() > 0.5 * (seg == ids[obj.name]).sum(), obj.name
        assert on_object.sum() > 0.8 * mask.sum(), obj.name


def test_cli_synth_and_preview(synthetic_upload: Path, tmp_path: Path) -> None:
    from flows.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["preview", str(synthetic_upload), "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    sheet = cv2.imread(str(tmp_path / f"{synthetic_upload.name}_preview.png"))
    assert sheet is not None and sheet.shape[0] > 704
    assert (tmp_path / f"{synthetic_upload.name}_preview.rrd").stat().st_size > 100_000
    result = runner.invoke(app, ["synth", "--task", "nope", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "unknown task" in result.output


@pytest.mark.slow
def test_cli_synth_writes_uploads_with_done_markers(tmp_path: Path) -> None:
    from flows.cli import app

    result = CliRunner().invoke(
        app, ["synth", "--episodes", "2", "--seed", "1", "--out", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in (tmp_path / "serve_bread").iterdir())
    assert len([n for n in names if n.endswith(".done")]) == 2


@settings(max_examples=30, deadline=None)
@given(
    opening=st.floats(0.0, 1.0),
    rotvec=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    position=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
    mirror=st.booleans(),
)
def test_hand_is_rigid_and_pinches_at_its_pinch_frame(opening, rotvec, position, mirror) -> None:
    """Bones keep their length at every opening; the tip midpoint sits at the pinch frame."""
    T = make_T(Rotation.from_rotvec(rotvec).as_matrix(), np.array(position))
    lm = landmarks_world(T, opening, mirror)
    rest = hand_landmarks_local(1.0, mirror)
    for i, j, _ in SKELETON_BONES[:14]:  # the finger bones (palm bones are fixed anyway)
        assert np.isclose(
            np.linalg.norm(lm[i] - lm[j]), np.linalg.norm(rest[i] - rest[j]), atol=1e-6
        )
    assert np.allclose((lm[THUMB_TIP] + lm[INDEX_TIP]) / 2, position, atol=1e-9)
    if mirror:  # the left hand is the right hand's mirror image
        right = hand_landmarks_local(opening, False)
        assert np.allclose(hand_landmarks_local(opening, True), right * [-1, 1, 1])


def test_pinch_closes_thumb_and_index() -> None:
    distances = [
        np.linalg.norm(np.subtract(*hand_landmarks_local(o)[[THUMB_TIP, INDEX_TIP]]))
        for o in np.linspace(0.0, 1.0, 11)
    ]
    assert np.all(np.diff(distances) > 0)  # opening more opens the pinch
    assert distances[0] < 0.03 and distances[-1] > 0.08


def test_fisheye_warp_puts_a_ray_where_the_calibration_projects_it() -> None:
    json_text = DEFAULT_CALIBRATION_JSON.read_text()
    camera = rgb_calibration(json_text, 704)
    warp = fisheye_warp(json_text, 704, 512, 124.0)
    f = 256 / np.tan(np.deg2rad(62.0))
    for ray in ([0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [-0.6, 0.5, 1.0], [0.9, 0.9, 1.0]):
        x, y, z = ray
        # The upright pinhole (MuJoCo camera): column from -y, row from +x of the stored frame.
        pinhole = np.zeros((512, 512), np.float32)
        col, row = 255.5 - f * y / z, 255.5 + f * x / z
        r, c = round(row), round(col)
        pinhole[r - 1 : r + 2, c - 1 : c + 2] = 1
        fisheye = warp(pinhole)
        vs, us = np.nonzero(fisheye > 0.2)
        expected = camera.project(np.array(ray))
        assert np.hypot(us.mean() - expected[0], vs.mean() - expected[1]) < 2.0, ray


def test_frames_are_stored_rotated_as_aria_stores_them(synthetic_upload: Path) -> None:
    """Rotating a stored frame 90 degrees clockwise makes it upright: world up is image up."""
    recording = open_recording(synthetic_upload)
    camera = recording.rgb_calibration
    gt = read_ground_truth(synthetic_upload)
    T = gt.array("T_world_rgb")[-1]
    ahead = T[:3, 3] + T[:3, 2] * 1.0
    above, below = (
        camera.project(transform_points(invert_T(T), ahead + dz * np.array([0.0, 0.0, 1.0])))
        for dz in (0.2, -0.2)
    )
    h = camera.get_image_size()[1]
    # cv2.ROTATE_90_CLOCKWISE maps stored (u, v) to upright (h - 1 - v, u): upright row = u.
    assert above[0] < below[0]
    assert abs((h - 1 - above[1]) - (h - 1 - below[1])) < abs(above[0] - below[0])


def test_hand_never_passes_through_the_table_top() -> None:
    for seed in range(10):
        rng = np.random.default_rng(seed)
        layout = SERVE.sample_layout(rng)
        demo = SERVE.script(layout, rng)
        t = np.arange(0.0, demo.duration_s, 1 / 30)
        lm = demo.hand(t)[0][(t > demo.phase_bounds[-2][1])]  # manipulation and hold
        height = lm[..., 2] - layout.table_height_m
        over_table = (lm[..., 1] > 0) & (np.abs(lm[..., 0]) < TABLE_SIZE_XY[0] / 2)
        assert not (over_table & (height < 0.0) & (height > -TABLE_THICKNESS)).any(), seed


def test_min_jerk_profile_stays_within_its_ends() -> None:
    # Near s = 1 the quintic rounds to 1 + 1 ulp (at s = 0.99999496 among others); one such
    # frame in about 1,300 sampled demonstrations made Slerp refuse the whole pinch track.
    s = np.linspace(0.99999, 1.0, 20001)
    quintic = s**3 * (10 - 15 * s + 6 * s**2)
    assert (quintic > 1.0).any()
    profile = _min_jerk(s)
    assert profile.max() == 1.0
    assert np.array_equal(profile[quintic <= 1.0], quintic[quintic <= 1.0])


def _sweep_baseline_m(episode_seed: int) -> float:
    """The camera travel the objects stage gets from one scripted episode, without rendering:
    phase detection on the true head and in-view palm picks the first manipulation frame, as
    the pipeline does on the decoded recording, then the stage's own window rule applies."""
    rng = np.random.default_rng(episode_seed)
    demo = SERVE.script(SERVE.sample_layout(rng), rng)
    fps = SynthParams().fps
    t_s = np.arange(demo.num_frames(fps)) / fps
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    calibration_json = DEFAULT_CALIBRATION_JSON.read_text()
    T_world_rgb = demo.T_world_rgb(t_s)
    palm = demo.hand(t_s)[0][:, PALM_CENTER]
    seen = _in_view(rgb_calibration(calibration_json, 704), T_world_rgb, palm[:, None])[:, 0]
    palms = np.where(seen[:, None], palm, np.nan)[:, None]
    T_world_device = T_world_rgb @ invert_T(T_device_rgb(calibration_json))
    first = detect_phases(t_ns, T_world_device, palms).episodes[0][0]
    window = OBJECT_SWEEP.model_copy(update={"min_baseline_m": 1e-9, "max_frames": len(t_s)})
    idx = select_sweep_frames(t_ns, T_world_rgb, first, window)
    return float(pdist(T_world_rgb[idx, :3, 3]).max())


@pytest.mark.parametrize(
    "seeds",
    [
        pytest.param(range(1), id="seed0"),
        pytest.param(range(40), id="40seeds", marks=pytest.mark.slow),
    ],
)
def test_every_sweep_gives_the_objects_stage_its_parallax(seeds: range) -> None:
    """`humanego synth --seed S --episodes 12`: no recording is rejected by the objects stage
    for too little parallax (seed 0 episode 5 once moved only 1.9 cm)."""
    baselines = {
        (seed, index): _sweep_baseline_m(_episode_seed(seed, index))
        for seed in seeds
        for index in range(12)
    }
    short = {k: round(v, 4) for k, v in baselines.items() if v < OBJECT_SWEEP.min_baseline_m}
    assert not short
    # The margin, less the head sway's few millimetres.
    assert min(baselines.values()) > 0.9 * SWEEP_BASELINE_MARGIN * OBJECT_SWEEP.min_baseline_m


def test_timeline_refuses_a_sweep_step_below_the_parallax_baseline() -> None:
    with pytest.raises(ValidationError, match=r"sweep_pan_step_m: lower bound 0\.01 m is under"):
        TimelineParams(sweep_pan_step_m=(0.01, 0.04))


def test_timeline_refuses_a_sweep_longer_than_the_objects_window() -> None:
    with pytest.raises(ValidationError, match=r"more than the objects stage's 4\.0 s window"):
        TimelineParams(sweep_s=(1.2, 3.0))


def test_the_resting_hand_retargets_to_an_open_gripper() -> None:
    """Idle frames (the hand at rest before reaching and after retracting) must not read as a
    closed gripper: at the old rest opening they did, and the policy closed when idle."""
    retarget = RetargetParams()
    for seed in range(5):
        rng = np.random.default_rng(seed)
        demo = SERVE.script(SERVE.sample_layout(rng), rng)
        keys = demo.hand_keys
        rest = np.r_[np.linspace(keys[0].t, keys[1].t, 10), np.linspace(keys[-2].t, keys[-1].t, 10)]
        g = grasp_from_landmarks(demo.hand(rest)[0], retarget.d_min_m, retarget.d_max_m)
        assert g.min() > retarget.closed_below, (seed, g.min())


def test_hand_params_refuse_a_rest_opening_that_reads_closed() -> None:
    with pytest.raises(ValidationError, match=r"rest_opening: 0\.7 retargets to a gripper"):
        HandParams(rest_opening=0.7)


def test_the_hand_hovers_over_the_robots_start_region_before_the_descent() -> None:
    """The pre-grasp hover covers where the robot starts (sim_eval/env.py EnvParams: above the
    bread, within 5 cm sideways, the jaw yawed), from every side, and the pinch lands
    anywhere along the croissant's middle, not only at its centre."""
    hand, env = HandParams(), EnvParams()
    offsets, heights, yaws, along = [], [], [], []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        layout = SERVE.sample_layout(rng)
        keys = SERVE.script(layout, rng).hand_keys
        pre, grasp = keys[3].T_world_pinch, keys[4].T_world_pinch
        croissant = layout.object("croissant").T
        along.append((grasp[:3, 3] - croissant[:3, 3]) @ croissant[:3, 0])
        offsets.append(pre[:2, 3] - grasp[:2, 3])
        heights.append(pre[2, 3] - grasp[2, 3])
        yaws.append(Rotation.from_matrix(grasp[:3, :3].T @ pre[:3, :3]).magnitude())
    offsets = np.array(offsets)
    assert np.abs(offsets).max() <= hand.pre_grasp_offset_m + 1e-9
    assert (offsets.min(axis=0) < -0.03).all() and (offsets.max(axis=0) > 0.03).all()
    assert env.start_offset_m <= hand.pre_grasp_offset_m
    assert min(heights) < env.start_height_m[0] < env.start_height_m[1] <= max(heights) + 0.01
    assert max(yaws) <= np.deg2rad(hand.pre_grasp_yaw_deg) + 1e-6
    assert max(yaws) > np.deg2rad(30.0)
    assert max(np.abs(along)) <= hand.grasp_along_axis_m + 1e-9
    assert min(along) < -0.02 and max(along) > 0.02
