"""Visual stage (paper 3.2): hand-arm masks, inpainting backends, policy images, preview."""

from __future__ import annotations

import av
import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.errors import NotFoundError, StageError
from schemas.geometry import make_T
from tasks.decode import decode_jpeg, encode_jpeg
from tasks.perception.inpaint import (
    BackgroundPlate,
    CameraView,
    InpaintParams,
    OpenCVInpainter,
    Plane,
    PlateInpainter,
    horizontal_plane,
    make_inpainter,
    plane_homography,
)
from tasks.render import jaw_centres_px, project_points
from tasks.visual import (
    VisualParams,
    background_plates,
    capsule_mask,
    hand_arm_mask,
    landmarks_in_camera,
    make_policy_image,
    up_in_camera,
    visual_frames,
    write_episode_preview,
)
from tests.fixtures.visual import (
    HEIGHT,
    K_POLICY,
    TABLE,
    UP_CAM,
    WIDTH,
    camera_looking_at,
    default_hand_pose,
    draw_arm,
    hand_landmarks_cam,
    hands,
    render_table,
    table_texture,
)

PARAMS = VisualParams()
NO_HAND = np.full((21, 3), np.nan)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-0.12, 0.12),
    st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    st.floats(0.0, 1.0),
)
def test_mask_covers_every_landmark_and_reaches_the_border(offset_x, rotvec, pinch):
    T_cam_hand = default_hand_pose(offset_x)
    T_cam_hand[:3, :3] = T_cam_hand[:3, :3] @ Rotation.from_rotvec(rotvec).as_matrix()
    landmarks = hand_landmarks_cam(T_cam_hand, pinch)
    mask = hand_arm_mask(hands(landmarks), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    uv, _ = project_points(landmarks, K_POLICY)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
    cols, rows = np.round(uv[inside]).astype(int).T
    assert mask[rows, cols].all()
    border = np.concatenate([mask[0], mask[-1], mask[:, 0], mask[:, -1]])
    assert border.any(), "the forearm runs out of the image"


def test_forearm_points_away_from_the_fingers():
    mask = hand_arm_mask(
        hands(hand_landmarks_cam(default_hand_pose())), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS
    )
    # The fingers reach up the image, the forearm down to the bottom row, not the top.
    assert mask[-1].any() and not mask[0].any()
    assert mask.mean() < 0.2


def test_mask_covers_the_drawn_arm_without_swallowing_the_scene(table_views):
    landmarks = hand_landmarks_cam(default_hand_pose(0.03), 0.4)
    _, truth = draw_arm(table_views["background"], hands(landmarks), K_POLICY)
    mask = hand_arm_mask(hands(landmarks), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    assert (mask & truth).sum() / truth.sum() >= 0.99
    assert (mask & truth).sum() / mask.sum() >= 0.5


def test_absent_hand_masks_nothing_and_two_hands_mask_both():
    assert not hand_arm_mask(hands(NO_HAND), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS).any()
    left = hand_landmarks_cam(default_hand_pose(-0.1))
    right = hand_landmarks_cam(default_hand_pose(0.1))
    both = hand_arm_mask(hands(right, left), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    one = hand_arm_mask(hands(NO_HAND, left), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    assert both.sum() > 1.5 * one.sum()
    assert not (one & ~both).any()


def test_hand_reaching_behind_the_camera_is_clipped_not_mirrored():
    T_cam_hand = make_T(np.eye(3), [0.0, 0.05, 0.0])  # wrist in the camera plane
    T_cam_hand[:3, :3] = Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix()  # fingers +z
    landmarks = hand_landmarks_cam(T_cam_hand)
    assert (landmarks[:, 2] <= 0.03).any() and (landmarks[:, 2] > 0.1).any()
    mask = hand_arm_mask(hands(landmarks), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    assert mask.any() and mask[HEIGHT // 2 :].mean() > mask[: HEIGHT // 3].mean()


def test_robot_links_mask_like_the_hand_and_drop_what_is_behind_the_camera():
    # A link 2 cm in radius from the image centre to 10 cm right, at 0.5 m; a second link
    # entirely behind the camera.
    starts = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, -0.5]])
    ends = np.array([[0.1, 0.0, 0.5], [0.1, 0.0, -0.4]])
    mask = capsule_mask(starts, ends, 0.02, K_POLICY, HEIGHT, WIDTH, PARAMS)
    radius_px = K_POLICY[0, 0] * 0.02 / 0.5 + PARAMS.dilation_px
    rows, cols = np.nonzero(mask)
    assert abs((rows.max() - rows.min() + 1) - 2 * radius_px) <= 2
    assert abs(cols.max() - (159.5 + K_POLICY[0, 0] * 0.1 / 0.5 + radius_px)) <= 2
    assert abs(cols.min() - (159.5 - radius_px)) <= 2


def test_mask_rejects_landmarks_of_the_wrong_shape():
    with pytest.raises(StageError, match=r"expected \(2, 21, 3\)"):
        hand_arm_mask(np.zeros((2, 20, 3)), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)


def _masked_mae(image: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    return float(np.abs(image.astype(int) - truth.astype(int))[mask].mean())


def test_opencv_inpainting_restores_a_smooth_table_within_20_levels():
    texture = table_texture(seed=5, smooth_px=6.0)
    T_world_cam = camera_looking_at(np.array([0.0, -0.45, 0.45]), np.array([0.0, 0.05, 0.0]))
    background = render_table(texture, T_world_cam, K_POLICY)
    landmarks = hand_landmarks_cam(default_hand_pose(), 0.3)
    with_arm, _ = draw_arm(background, hands(landmarks), K_POLICY)
    mask = hand_arm_mask(hands(landmarks), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    view = CameraView(K_POLICY, T_world_cam)
    out = OpenCVInpainter(InpaintParams(backend="opencv")).inpaint(with_arm, mask, view)
    assert _masked_mae(out, background, mask) <= 20
    np.testing.assert_array_equal(out[~mask], with_arm[~mask])


def test_plate_inpainting_restores_a_sharp_table_seen_from_another_viewpoint(table_views):
    landmarks = hand_landmarks_cam(default_hand_pose(0.02), 0.5)
    with_arm, _ = draw_arm(table_views["background"], hands(landmarks), K_POLICY)
    mask = hand_arm_mask(hands(landmarks), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    # The plate itself shows the hand elsewhere; its own mask keeps those pixels out.
    plate_landmarks = hand_landmarks_cam(default_hand_pose(-0.1))
    plate_image, _ = draw_arm(table_views["plate_image"], hands(plate_landmarks), K_POLICY)
    plate_valid = ~hand_arm_mask(hands(plate_landmarks), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    plate = BackgroundPlate(plate_image, plate_valid, table_views["plate_view"])
    params = InpaintParams()
    out = PlateInpainter([plate], TABLE, params).inpaint(with_arm, mask, table_views["view"])
    plate_mae = _masked_mae(out, table_views["background"], mask)
    opencv = OpenCVInpainter(params).inpaint(with_arm, mask, table_views["view"])
    assert plate_mae <= 20
    assert plate_mae < 0.5 * _masked_mae(opencv, table_views["background"], mask)
    np.testing.assert_array_equal(out[~mask], with_arm[~mask])


def test_plate_inpainting_fills_a_mask_larger_than_one_opencv_remap_row(table_views):
    # A robot arm near the camera covers half the frame: more pixels than remap's 32767 limit.
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[:, : WIDTH * 3 // 4] = True
    assert mask.sum() > 32767
    plate = BackgroundPlate(
        table_views["plate_image"], np.ones((HEIGHT, WIDTH), bool), table_views["plate_view"]
    )
    covered = table_views["background"].copy()
    covered[mask] = (40, 40, 40)
    out = PlateInpainter([plate], TABLE, InpaintParams()).inpaint(
        covered, mask, table_views["view"]
    )
    assert _masked_mae(out, table_views["background"], mask) <= 20


def test_memory_and_forgetting_leave_no_ghost_of_a_moved_object(table_views):
    view, background = table_views["view"], table_views["background"]
    covering = hand_landmarks_cam(default_hand_pose(0.0), 0.3)
    mask = hand_arm_mask(hands(covering), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    rows, cols = np.nonzero(mask[: HEIGHT * 3 // 4])  # a spot under the hand, on the table
    u, v = float(np.median(cols)), float(np.median(rows))
    # At sweep time an object stood there (a red disc in the plate); it has been moved since.
    H = plane_homography(view, table_views["plate_view"], TABLE)
    x, y, w = H @ [u, v, 1.0]
    plate_image = table_views["plate_image"].copy()
    cv2.circle(plate_image, (round(x / w), round(y / w)), 10, (230, 20, 20), -1)
    plate = BackgroundPlate(plate_image, np.ones((HEIGHT, WIDTH), bool), table_views["plate_view"])
    spot = np.zeros_like(mask)
    cv2.circle(spot, (round(u), round(v)), 5, 1, -1)
    spot = spot.astype(bool) & mask

    elsewhere = hand_landmarks_cam(default_hand_pose(-0.15), 0.3)
    earlier, _ = draw_arm(background, hands(elsewhere), K_POLICY)
    now, _ = draw_arm(background, hands(covering), K_POLICY)
    earlier_mask = hand_arm_mask(hands(elsewhere), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    assert not (earlier_mask & spot).any()

    inpainter = PlateInpainter([plate], TABLE, InpaintParams())
    inpainter.inpaint(earlier, earlier_mask, view)
    remembered = inpainter.inpaint(now, mask, view)
    from_plate_only = PlateInpainter([plate], TABLE, InpaintParams()).inpaint(now, mask, view)
    ghost_mae = _masked_mae(from_plate_only, background, spot)
    assert _masked_mae(remembered, background, spot) <= 20
    assert ghost_mae > 60

    # Without the earlier frame, forgetting the object's old place (it was carried off)
    # leaves the spot to OpenCV: table colours from around it, not the object.
    ray = np.linalg.inv(K_POLICY) @ [u, v, 1.0]
    direction = view.T_world_cam[:3, :3] @ ray
    centre = view.T_world_cam[:3, 3]
    old_place = centre - centre[2] / direction[2] * direction  # on the table, z = 0
    forgetful = PlateInpainter([plate], TABLE, InpaintParams())
    forgetful.forget(old_place[None], InpaintParams().moved_object_radius_m)
    filled = forgetful.inpaint(now, mask, view).astype(float)

    def redness(image):
        return float((image[..., 0] - image[..., 1:].mean(axis=-1))[spot].mean())

    assert redness(from_plate_only.astype(float)) > redness(background.astype(float)) + 100
    assert abs(redness(filled) - redness(background.astype(float))) < 30


def test_plate_inpainting_without_plates_falls_back_to_opencv(table_views):
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[100:140, 150:190] = True
    image = table_views["background"]
    out = PlateInpainter([], TABLE, InpaintParams()).inpaint(image, mask, table_views["view"])
    expected = OpenCVInpainter(InpaintParams()).inpaint(image, mask, table_views["view"])
    np.testing.assert_array_equal(out, expected)


def test_table_plane_sits_under_the_object_points():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.random((200, 2)), 0.75 + 0.1 * rng.random(200)])
    points[0, 2] = 0.2  # one triangulation outlier far below the table
    plane = horizontal_plane(points)
    assert 0.75 <= plane.offset_m <= 0.76
    with pytest.raises(StageError, match="no finite object keypoints"):
        horizontal_plane(np.full((3, 3), np.nan))


def test_plate_backend_needs_a_table_plane():
    with pytest.raises(StageError, match="needs the table plane"):
        make_inpainter(InpaintParams(backend="plate"))


def test_policy_image_changes_only_masked_and_drawn_pixels(table_views):
    landmarks = hand_landmarks_cam(default_hand_pose(), 0.2)
    with_arm, _ = draw_arm(table_views["background"], hands(landmarks), K_POLICY)
    mask = hand_arm_mask(hands(landmarks), UP_CAM, K_POLICY, HEIGHT, WIDTH, PARAMS)
    T_cam_ee = np.stack([make_T(np.eye(3), [0.0, 0.0, 0.4]), np.full((4, 4), np.nan)])
    keypoints = [np.array([[0.05, 0.05, 0.5]])]
    inpainter = make_inpainter(InpaintParams(backend="opencv"))
    out = make_policy_image(
        with_arm,
        mask,
        T_cam_ee,
        np.array([True, False]),
        np.array([0.5, 0.0]),
        np.array([False, False]),
        keypoints,
        table_views["view"],
        PARAMS,
        inpainter,
    )
    changed = (out != with_arm).any(axis=2)
    near_centre = np.zeros_like(changed)
    near_centre[80:160, 110:210] = True  # the gripper at the image centre and the dot beside it
    assert not (changed & ~mask & ~near_centre).any()
    assert (changed & near_centre & ~mask).sum() > 100
    assert (out[mask].astype(int) - np.array([222, 168, 140])).__abs__().mean() > 30


def test_jpeg_round_trip_keeps_the_policy_image():
    image = render_table(
        table_texture(seed=1, smooth_px=4.0),
        camera_looking_at(np.array([0.0, -0.45, 0.45]), np.array([0.0, 0.05, 0.0])),
        K_POLICY,
    )
    decoded = decode_jpeg(encode_jpeg(image, PARAMS.jpeg_quality))
    assert decoded.shape == (HEIGHT, WIDTH, 3)
    assert np.abs(decoded.astype(int) - image.astype(int)).mean() < 4


def _episode(table_views, n: int):
    """n frames of the hand sliding right across the table, with its gripper and a keypoint."""
    view = table_views["view"]
    T_world_cam = np.repeat(view.T_world_cam[None], n, axis=0)
    landmarks_cam = np.stack(
        [hands(hand_landmarks_cam(default_hand_pose(-0.05 + 0.03 * i), 0.3)) for i in range(n)]
    )
    images = [draw_arm(table_views["background"], lm, K_POLICY)[0] for lm in landmarks_cam]
    R, t = view.T_world_cam[:3, :3], view.T_world_cam[:3, 3]
    landmarks_world = landmarks_cam @ R.T + t
    T_world_ee = np.repeat(
        np.stack([np.eye(4), view.T_world_cam @ make_T(np.eye(3), [0, 0, 0.4])])[None], n, axis=0
    )
    keypoints_world = np.tile(t + R @ [0.05, 0.05, 0.5], (n, 1, 1, 1))  # one object, one point
    flags = np.tile([False, True], (n, 1))
    return images, T_world_cam, landmarks_world, T_world_ee, flags, keypoints_world


def test_episode_frames_match_the_per_frame_functions(table_views):
    images, T_world_cam, landmarks_world, T_world_ee, valid, keypoints = _episode(table_views, 3)
    grasp, closed = np.full((3, 2), 0.6), np.zeros((3, 2), bool)
    inpainter = make_inpainter(InpaintParams(backend="opencv"))
    frames = list(
        visual_frames(
            iter(images), K_POLICY, T_world_cam, landmarks_world, T_world_ee, valid, grasp,
            closed, keypoints, PARAMS, inpainter,
        )
    )  # fmt: skip
    view = table_views["view"]
    for n, frame in enumerate(frames):
        mask = hand_arm_mask(
            landmarks_in_camera(landmarks_world[n], view.T_world_cam),
            up_in_camera(view.T_world_cam),
            K_POLICY,
            HEIGHT,
            WIDTH,
            PARAMS,
        )
        np.testing.assert_array_equal(frame.mask, mask)
        T_cam_ee = np.linalg.inv(view.T_world_cam) @ T_world_ee[n]
        keypoints_cam = [np.array([[0.05, 0.05, 0.5]])]
        expected = make_policy_image(
            images[n], mask, T_cam_ee, valid[n], grasp[n], closed[n], keypoints_cam, view,
            PARAMS, inpainter,
        )  # fmt: skip
        assert np.abs(frame.rendered.astype(int) - expected).max() <= 1


def test_sweep_plates_keep_their_own_hand_out(table_views):
    images, T_world_cam, landmarks_world, *_ = _episode(table_views, 2)
    plates = background_plates(images, K_POLICY, T_world_cam, landmarks_world, PARAMS)
    for image, plate in zip(images, plates, strict=True):
        skin = np.abs(image.astype(int) - table_views["background"]).sum(axis=2) > 0
        assert skin.any() and not (skin & plate.valid).any()


def test_preview_writes_side_by_side_video_and_rerun_file(tmp_path, table_views):
    images, T_world_cam, landmarks_world, T_world_ee, valid, keypoints = _episode(table_views, 5)
    frames = visual_frames(
        iter(images), K_POLICY, T_world_cam, landmarks_world, T_world_ee, valid,
        np.full((5, 2), 0.5), np.zeros((5, 2), bool), keypoints, PARAMS,
        make_inpainter(InpaintParams(backend="opencv")),
    )  # fmt: skip
    mp4, rrd = tmp_path / "preview.mp4", tmp_path / "preview.rrd"
    assert write_episode_preview(frames, mp4, rrd, fps=30) == 5
    with av.open(str(mp4)) as container:
        decoded = [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
    assert len(decoded) == 5 and decoded[0].shape == (HEIGHT, 4 * WIDTH, 3)
    assert rrd.stat().st_size > 10_000


# --- Acceptance on a synthetic recording (issue 5), against the generator's ground truth ----


def _undistort_labels(undistort, labels: np.ndarray) -> np.ndarray:
    """The decode remap for a label image: nearest neighbour, so ids are not blended."""
    if undistort.shrunk_size is not None:
        labels = cv2.resize(labels, undistort.shrunk_size, interpolation=cv2.INTER_NEAREST)
    return cv2.remap(labels, undistort.map_x, undistort.map_y, cv2.INTER_NEAREST)


@pytest.fixture(scope="module")
def synthetic_policy_frames(synthetic_upload):
    """Decoded policy frames of the synthetic upload: manipulation frames with the hand in
    view (image, true hand-arm mask, hand-free image) and sweep frames for plates."""
    from sim_eval.ground_truth import read_ground_truth, render_ground_truth
    from sim_eval.head_camera import SEG_LEFT_HAND, SEG_RIGHT_HAND
    from tasks.decode import (
        DecodeParams,
        build_undistorter,
        frame_arrays,
        pinhole_camera,
        policy_calibration,
    )
    from tasks.recordings import open_recording

    recording = open_recording(synthetic_upload)
    decode = DecodeParams()
    target = policy_calibration(recording.rgb_calibration, decode)
    camera = pinhole_camera(target)
    undistort = build_undistorter(recording.rgb_calibration, target)
    arrays = frame_arrays(recording, camera)
    truth = read_ground_truth(synthetic_upload)
    phase = truth.array("phase")
    in_view = truth.array("right_in_view") & arrays.valid[:, 1]
    manipulation = np.nonzero((phase == "manipulation") & in_view)[0]
    chosen = manipulation[np.linspace(0, len(manipulation) - 1, 8).round().astype(int)]
    sweep = np.nonzero(phase == "sweep")[0]
    plates = sweep[np.linspace(0, len(sweep) - 1, 6).round().astype(int)]
    wanted = set(chosen.tolist()) | set(plates.tolist())
    images = {
        frame.index: undistort(frame.image)
        for frame in recording.iter_frames(0, int(max(wanted)) + 1)
        if frame.index in wanted
    }
    rendered = render_ground_truth(synthetic_upload, chosen)
    arm_ids = [SEG_LEFT_HAND, SEG_RIGHT_HAND]
    return {
        "K": camera.K,
        "arrays": arrays,
        "chosen": chosen,
        "plates": plates,
        "images": images,
        "truth_masks": [
            np.isin(_undistort_labels(undistort, s), arm_ids) for s in rendered.segmentation
        ],
        "hand_free": [undistort(image) for image in rendered.rgb_without_human],
        "table_height_m": truth.layout.table_height_m,
    }


def _frame_mask(frames, k: int) -> np.ndarray:
    arrays = frames["arrays"]
    T_world_cam = arrays.T_world_camera[k]
    return hand_arm_mask(
        landmarks_in_camera(arrays.landmarks_world[k], T_world_cam),
        up_in_camera(T_world_cam),
        frames["K"],
        HEIGHT,
        WIDTH,
        PARAMS,
    )


@pytest.mark.slow
def test_synthetic_mask_recall_and_precision_of_hand_and_arm_pixels(synthetic_policy_frames):
    frames = synthetic_policy_frames
    hits = masked = true = 0
    for k, truth in zip(frames["chosen"], frames["truth_masks"], strict=True):
        mask = _frame_mask(frames, k)
        hits, masked, true = hits + (mask & truth).sum(), masked + mask.sum(), true + truth.sum()
    assert hits / true >= 0.95
    assert hits / masked >= 0.7


@pytest.mark.slow
def test_synthetic_plate_inpainting_matches_the_hand_free_render(synthetic_policy_frames):
    frames = synthetic_policy_frames
    arrays, K = frames["arrays"], frames["K"]
    plates = [
        BackgroundPlate(
            frames["images"][k],
            ~_frame_mask(frames, k),
            CameraView(K, arrays.T_world_camera[k]),
        )
        for k in frames["plates"]
    ]
    # The table top from ground truth here; the pipeline places it under the triangulated
    # object keypoints (`horizontal_plane`). MPS drift (a few mm) separates the two worlds.
    plane = Plane(np.array([0.0, 0.0, 1.0]), frames["table_height_m"])
    inpainter = PlateInpainter(plates, plane, InpaintParams())
    errors = []
    for k, hand_free in zip(frames["chosen"], frames["hand_free"], strict=True):
        mask = _frame_mask(frames, k)
        out = inpainter.inpaint(frames["images"][k], mask, CameraView(K, arrays.T_world_camera[k]))
        errors.append(_masked_mae(out, hand_free, mask))
    assert max(errors) <= 20


@pytest.mark.slow
def test_synthetic_gripper_jaw_midpoint_on_projected_ee_in_every_frame(synthetic_policy_frames):
    from tasks.retarget import retarget_hands

    arrays, K = synthetic_policy_frames["arrays"], synthetic_policy_frames["K"]
    result = retarget_hands(arrays.landmarks_world, arrays.confidence, arrays.valid)
    T_cam_ee = np.einsum("nij,nhjk->nhik", np.linalg.inv(arrays.T_world_camera), result.T_world_ee)
    worst = 0.0
    for n, hand in zip(*np.nonzero(result.valid), strict=True):
        ee_uv, in_front = project_points(T_cam_ee[n, hand, :3, 3], K)
        inside = in_front and 0 <= ee_uv[0] < WIDTH and 0 <= ee_uv[1] < HEIGHT
        if inside:
            jaws = jaw_centres_px(T_cam_ee[n, hand], result.grasp[n, hand], K, PARAMS.render)
            worst = max(worst, float(np.linalg.norm(jaws.mean(axis=0) - ee_uv)))
    assert 0 < worst <= 3.0


@pytest.mark.slow
def test_dataset_episode_preview_runs_the_visual_stage_on_the_artefacts(
    prefect_harness, data_settings, synthetic_upload, tmp_path
):
    from flows.cli.visual import preview_dataset_episode
    from flows.preprocess import preprocess
    from storage.registry import RecordingRow, Registry

    with Registry.from_settings(data_settings) as registry:
        registry.save_recording(
            RecordingRow(
                id="synthetic-0",
                task="serve_bread",
                status="accepted",
                kind="frames",
                device="test",
                original_name=synthetic_upload.name,
                raw_path=str(synthetic_upload),
            )
        )
    summary = preprocess(task="serve_bread")
    mp4, rrd = preview_dataset_episode(summary.dataset_id, 0, tmp_path)
    with av.open(str(mp4)) as container:
        count = sum(1 for _ in container.decode(video=0))
    assert count == summary.frames  # the synthetic upload has one episode
    assert rrd.stat().st_size > 10_000
    with pytest.raises(NotFoundError, match="no episode 5"):
        preview_dataset_episode(summary.dataset_id, 5, tmp_path)
