"""Synthetic human demonstrations as frames-recording uploads (DESIGN.md 4.1, 10).

One episode: sample a task's scene and its scripted demonstration (`SimTask.sample_layout` and
`SimTask.script`, sim_eval/tasks/), render the head camera's Aria fisheye frames, write the MPS
outputs through the shared MPS writers (tasks/recordings/mps_format.py) with the noise model
(sim_eval/noise.py), and the ground truth (sim_eval/ground_truth.py). An appearance preset
other than `nominal` (sim_eval/appearance.py) changes the table, clutter, lights, body and
camera. Everything follows from the seed, so one seed gives identical files.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import re
import shutil
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel

from schemas.constants import NUM_HAND_LANDMARKS, PALM_CENTER
from schemas.errors import HumanEgoError
from schemas.geometry import invert_T, transform_points
from sim_eval.appearance import APPEARANCES, AppearanceName, draw_appearance
from sim_eval.demonstration import PAPER_MODE, Demonstration, DemoParams
from sim_eval.fisheye import DEFAULT_CALIBRATION_JSON, T_device_rgb, rgb_calibration
from sim_eval.ground_truth import write_ground_truth
from sim_eval.head_camera import HeadCameraRenderer, segment_ids
from sim_eval.noise import NoiseParams, drift_transforms, hand_tracking_noise
from sim_eval.scenes import SceneCondition
from sim_eval.sensor import SensorEffects, exposure_gains, head_motion_px
from sim_eval.tasks import get_task
from tasks.recordings import frames as frames_format
from tasks.recordings import mps_format

logger = logging.getLogger(__name__)

GENERATOR_NAME = "humanego-synth"


class SynthParams(BaseModel):
    """Rendering, timing and noise of synthetic uploads (defaults: an Aria Gen1 RGB stream)."""

    # Stored square RGB size: projectaria rescales the Gen1 RGB calibration to these only.
    width: Literal[704, 1408] = 704
    fps: float = 30.0
    # The wide pinhole view warped into the fisheye: covers the calibration's valid radius
    # (about 57 degrees off-axis) with margin; its size sets the detail at the image centre.
    render_size: int = 512
    fovy_deg: float = 124.0
    slam_fps: float = 30.0  # hand tracking rows at SLAM frame times
    slam_offset_ms: float = 11.0  # SLAM frames are not at RGB frame times
    trajectory_hz: float = 1000.0
    crf: int = 20
    preset: str = "ultrafast"  # libx264: encoding costs about as much as rendering otherwise
    noise: NoiseParams = NoiseParams()
    demo: DemoParams = DemoParams()
    condition: SceneCondition | None = None
    # Table, clutter, lights, body and camera (sim_eval/appearance.py PRESETS); `nominal` is
    # the scene built for the colour detector, unchanged.
    appearance: AppearanceName = "nominal"


def episode_name(task: str, seed: int, index: int) -> str:
    return f"synth_{task}_s{seed}_e{index:04d}"


def _episode_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def upload_episode_seed(name: str) -> tuple[str, int] | None:
    """The task and `generate_episode` seed of an upload named by `episode_name`; None for any
    other name."""
    match = re.fullmatch(r"synth_(\w+)_s(\d+)_e(\d+)", name)
    if match is None:
        return None
    return match[1], _episode_seed(int(match[2]), int(match[3]))


def _hands_at(demo: Demonstration, t_s: np.ndarray) -> dict[str, np.ndarray]:
    """Both hands' arrays at times; the left hand is absent in single-arm tasks (NaN)."""
    lm, elbow, shoulder = demo.hand(t_s)
    if demo.left is not None:
        left = demo.left.hand(t_s)
    else:
        left = (np.full_like(lm, np.nan), np.full_like(elbow, np.nan), np.full_like(elbow, np.nan))
    return {
        "right_landmarks_world": lm,
        "right_elbow_world": elbow,
        "right_shoulder_world": shoulder,
        "left_landmarks_world": left[0],
        "left_elbow_world": left[1],
        "left_shoulder_world": left[2],
    }


def _in_view(camera, T_world_rgb: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """(N, P) whether world points (N, P, 3) project inside the image of camera poses (N)."""
    points_rgb = transform_points(invert_T(T_world_rgb)[:, None], points_world)
    out = np.zeros(points_rgb.shape[:2], dtype=bool)
    for idx in np.ndindex(*out.shape):
        p = points_rgb[idx]
        if np.isfinite(p).all() and p[2] > 0.02:
            out[idx] = camera.project(p) is not None
    return out


def _render_frames(
    make_renderer: Callable[[], HeadCameraRenderer],
    T_world_rgb: np.ndarray,
    hands: dict[str, np.ndarray],
    objects: dict[str, np.ndarray],
    joints: dict[str, np.ndarray],
    progress: Callable[[], None] | None,
    sensor: SensorEffects | None = None,
) -> Iterator[np.ndarray]:
    """Stored frames in order, rendered in a second thread so that encoding overlaps rendering,
    through the sensor's effects if any.

    The renderer is created in that thread: an EGL context belongs to the thread that made it.
    """
    frames: queue.Queue = queue.Queue(maxsize=6)
    stop = threading.Event()

    def work() -> None:
        try:
            renderer = make_renderer()
            try:
                for k in range(len(T_world_rgb)):
                    if stop.is_set():
                        return
                    renderer.set_state(
                        T_world_rgb[k],
                        {  # an absent hand's NaN landmarks hide it
                            side: (
                                hands[f"{side}_landmarks_world"][k],
                                hands[f"{side}_elbow_world"][k],
                                hands[f"{side}_shoulder_world"][k],
                            )
                            for side in ("left", "right")
                        },
                        {name: poses[k] for name, poses in objects.items()},
                        {name: q[k] for name, q in joints.items()},
                    )
                    image = renderer.render_rgb()
                    frames.put(image if sensor is None else sensor(k, image))
            finally:
                renderer.close()
            frames.put(None)
        except BaseException as error:  # re-raised in the consuming thread
            frames.put(error)

    thread = threading.Thread(target=work, name="synth-render", daemon=True)
    thread.start()
    try:
        while (item := frames.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            yield item
            if progress is not None:
                progress()
    finally:
        stop.set()
        while thread.is_alive():  # unblock a producer waiting on a full queue
            with contextlib.suppress(queue.Empty):
                frames.get(timeout=0.05)
        thread.join()


def generate_episode(
    task: str,
    seed: int,
    out_dir: Path,
    params: SynthParams | None = None,
    progress: Callable[[], None] | None = None,
) -> Path:
    """Write one complete frames-recording upload into `out_dir` (created; must not exist)."""
    p = params or SynthParams()
    sim = get_task(task)
    rng = np.random.default_rng(seed)
    layout = sim.sample_layout(rng, p.condition)
    if p.appearance != "nominal":  # its own stream: the layout and the script stay the same
        stream = [seed, 2, APPEARANCES.index(p.appearance)]
        look_rng = np.random.default_rng(np.random.SeedSequence(stream))
        look = draw_appearance(p.appearance, layout, sim.spec, look_rng)
        layout = layout.model_copy(update={"appearance": look})
    demo = sim.script(layout, rng, p.demo)
    calibration_json = DEFAULT_CALIBRATION_JSON.read_text()
    camera = rgb_calibration(calibration_json, p.width)
    T_dev_rgb = T_device_rgb(calibration_json)

    # Device-time clocks: RGB frames, SLAM frames (hand rows) and the 1 kHz trajectory.
    t0_ns = int(rng.integers(20, 2000)) * 1_000_000_000
    num_frames = demo.num_frames(p.fps)
    rgb_ns = t0_ns + np.round(np.arange(num_frames) * 1e9 / p.fps).astype(np.int64)
    slam_start_ns = t0_ns + int(p.slam_offset_ms * 1e6)
    num_slam = int((rgb_ns[-1] - slam_start_ns) * 1e-9 * p.slam_fps) + 1
    slam_ns = slam_start_ns + np.round(np.arange(num_slam) * 1e9 / p.slam_fps).astype(np.int64)
    margin_ns = 50_000_000
    traj_us = np.arange(
        (t0_ns - margin_ns) // 1000,
        (rgb_ns[-1] + margin_ns) // 1000 + 1,
        int(1e6 / p.trajectory_hz),
    )

    def seconds(t_ns: np.ndarray) -> np.ndarray:
        return (np.asarray(t_ns, dtype=np.int64) - t0_ns) * 1e-9

    # --- ground truth at RGB frames -------------------------------------------------------------
    t_rgb = seconds(rgb_ns)
    T_world_rgb = demo.T_world_rgb(t_rgb)
    T_world_device = T_world_rgb @ invert_T(T_dev_rgb)
    hands = _hands_at(demo, t_rgb)
    objects = demo.object_poses(t_rgb)
    joints = demo.joint_positions(t_rgb) if layout.joints else {}
    names = [o.name for o in layout.objects]
    lm_in_view = _in_view(camera, T_world_rgb, hands["right_landmarks_world"])
    left_in_view = _in_view(camera, T_world_rgb, hands["left_landmarks_world"])
    left_grasp = demo.left.grasped(t_rgb) if demo.left else np.zeros(num_frames, dtype=bool)
    phases = demo.phase_at(t_rgb)
    sweep_mode = PAPER_MODE["sweep_pan" if demo.sweep_kind == "pan" else "sweep_walk"]
    columns: dict[str, np.ndarray] = {
        "frame_index": np.arange(num_frames),
        "timestamp_ns": rgb_ns,
        "phase": phases,
        "paper_mode": np.array([sweep_mode if ph == "sweep" else PAPER_MODE[ph] for ph in phases]),
        "T_world_rgb": T_world_rgb,
        "T_world_device": T_world_device,
        **hands,
        "right_in_view": lm_in_view[:, PALM_CENTER],
        "right_landmarks_in_view": lm_in_view.sum(axis=1),
        "right_grasp": demo.grasped(t_rgb),
        "left_in_view": left_in_view[:, PALM_CENTER],
        "left_landmarks_in_view": left_in_view.sum(axis=1),
        "left_grasp": left_grasp,
    }
    for name in names:
        columns[f"{name}_T_world"] = objects[name]
        columns[f"{name}_in_view"] = _in_view(camera, T_world_rgb, objects[name][:, None, :3, 3])[
            :, 0
        ]
    for name, q in joints.items():
        columns[f"{name}_q"] = q

    # --- MPS outputs with noise -----------------------------------------------------------------
    noise_rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    t_slam = seconds(slam_ns)
    T_world_device_slam = demo.T_world_rgb(t_slam) @ invert_T(T_dev_rgb)
    lm_slam = np.full((num_slam, 2, NUM_HAND_LANDMARKS, 3), np.nan)
    lm_slam[:, 1] = demo.hand(t_slam)[0]
    if demo.left is not None:  # MPS order: left hand first (tasks/recordings/mps_format.py)
        lm_slam[:, 0] = demo.left.hand(t_slam)[0]
    palms = lm_slam[:, :, PALM_CENTER]
    tracked = _in_view(camera, demo.T_world_rgb(t_slam), palms)  # NaN (absent): untracked
    lm_device = transform_points(invert_T(T_world_device_slam)[:, None, None], lm_slam)
    lm_noisy, confidence = hand_tracking_noise(lm_device, tracked, p.slam_fps, p.noise, noise_rng)
    t_traj = seconds(traj_us * 1000)
    T_traj = demo.T_world_rgb(t_traj) @ invert_T(T_dev_rgb)
    T_traj = drift_transforms(t_traj, demo.duration_s, p.noise, noise_rng) @ T_traj

    # --- write the upload -----------------------------------------------------------------------
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True)
    frames_format.write_recording_info(
        out_dir,
        frames_format.FramesRecordingInfo(
            device=GENERATOR_NAME,
            profile="synthetic",
            fps=p.fps,
            synthetic=True,
            width=p.width,
            height=p.width,
        ),
    )
    frames_format.write_device_calibration(out_dir, calibration_json)
    frames_format.write_rgb_timestamps(out_dir, rgb_ns)
    mps = out_dir / frames_format.MPS_DIR
    mps_format.write_closed_loop_trajectory(
        mps / mps_format.TRAJECTORY_CSV, traj_us, T_traj, quality_score=p.noise.quality_score
    )
    mps_format.write_slam_summary(mps / mps_format.SLAM_SUMMARY_JSON, traj_us, T_traj)
    mps_format.write_hand_tracking_results(
        mps / mps_format.HAND_TRACKING_CSV, slam_ns // 1000, lm_noisy, confidence
    )
    mps_format.write_hand_summary(mps / mps_format.HAND_SUMMARY_JSON, confidence)

    def make_renderer() -> HeadCameraRenderer:
        return HeadCameraRenderer(sim, layout, calibration_json, p.width, p.render_size, p.fovy_deg)

    sensor = None
    if layout.appearance is not None:
        effects = layout.appearance.camera
        half_shutter_s = 0.5e-3 * effects.exposure_ms
        motion_px = head_motion_px(
            camera,
            demo.T_world_rgb(t_rgb - half_shutter_s),
            demo.T_world_rgb(t_rgb + half_shutter_s),
        )
        sensor = SensorEffects(effects, exposure_gains(effects, t_rgb), motion_px, p.width)
    images = _render_frames(make_renderer, T_world_rgb, hands, objects, joints, progress, sensor)
    written = frames_format.write_rgb_video(out_dir, images, p.fps, crf=p.crf, preset=p.preset)
    if written != num_frames:
        raise RuntimeError(f"rendered {written} frames, expected {num_frames}")

    scene = {
        "task": task,
        "seed": seed,
        "anchor": sim.spec.anchor,
        "layout": layout.model_dump(mode="json"),
        "segment_ids": segment_ids(layout),
        "render": {"width": p.width, "render_size": p.render_size, "fovy_deg": p.fovy_deg},
        "duration_s": demo.duration_s,
        "t0_ns": t0_ns,
        "sweep_kind": demo.sweep_kind,
        "phase_bounds_ns": [
            [name, t0_ns + int(a * 1e9), t0_ns + int(b * 1e9)] for name, a, b in demo.phase_bounds
        ],
        "grasp_ns": [t0_ns + int(demo.t_attach_s * 1e9), t0_ns + int(demo.t_detach_s * 1e9)],
        "noise": p.noise.model_dump(mode="json"),
    }
    if demo.left is not None:  # a bimanual task: the left hand's grasp, like grasp_ns
        left_ns = [demo.left.t_attach_s, demo.left.t_detach_s]
        scene["left_grasp_ns"] = [t0_ns + int(t * 1e9) for t in left_ns]
    if demo.pushes:  # a multi-step task's pushes: (object, start, end) like grasp_ns
        scene["push_ns"] = [
            [push.object, t0_ns + int(push.t_start_s * 1e9), t0_ns + int(push.t_end_s * 1e9)]
            for push in demo.pushes
        ]
    drives = demo.drives + (demo.left.drives if demo.left else ())
    if drives:  # the articulated parts the hands move: (joint, start, end)
        scene["drive_ns"] = [
            [drive.joint, t0_ns + int(drive.t_start_s * 1e9), t0_ns + int(drive.t_end_s * 1e9)]
            for drive in drives
        ]
    write_ground_truth(out_dir, columns, scene)
    return out_dir


def generate_upload(
    task: str, seed: int, index: int, inbox_task: Path, params: SynthParams
) -> Path:
    """Write into a hidden folder, rename into place, then drop the `.done` marker (ingest)."""
    name = episode_name(task, seed, index)
    partial = inbox_task / f".{name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    generate_episode(task, _episode_seed(seed, index), partial, params)
    final = inbox_task / name
    partial.rename(final)
    (inbox_task / f"{name}.done").touch()
    return final


def generate_uploads(
    task: str,
    episodes: int,
    seed: int,
    out_dir: Path,
    clean: bool = False,
    workers: int = 2,
    params: SynthParams | None = None,
    on_done: Callable[[Path], None] | None = None,
) -> list[Path]:
    """Write `episodes` uploads to `out_dir/<task>/<name>/` (+ `<name>.done`), in parallel.

    `out_dir` is the inbox root. Existing uploads of the same name are refused.
    """
    get_task(task)
    p = params or SynthParams()
    if clean:
        p = p.model_copy(update={"noise": NoiseParams.clean()})
    inbox_task = Path(out_dir) / task
    inbox_task.mkdir(parents=True, exist_ok=True)
    for i in range(episodes):
        existing = inbox_task / episode_name(task, seed, i)
        if existing.exists():
            raise HumanEgoError(f"{existing} exists: choose another --seed or --out")
    if workers <= 1 or episodes <= 1:
        paths = []
        for i in range(episodes):
            paths.append(generate_upload(task, seed, i, inbox_task, p))
            if on_done:
                on_done(paths[-1])
        return paths
    paths_by_index: dict[int, Path] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = {
            pool.submit(generate_upload, task, seed, i, inbox_task, p): i for i in range(episodes)
        }
        for future in as_completed(futures):
            paths_by_index[futures[future]] = future.result()
            if on_done:
                on_done(paths_by_index[futures[future]])
    return [paths_by_index[i] for i in range(episodes)]
