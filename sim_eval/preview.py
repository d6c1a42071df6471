"""Look at one recording: a contact sheet (PNG) and a Rerun `.rrd` (frames, camera path, hand
skeleton, objects). Works for any recording the readers open; objects come from ground truth
when the recording is synthetic.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from schemas.constants import HANDS
from schemas.geometry import matrix_to_quat_xyzw
from sim_eval.ground_truth import GROUND_TRUTH_DIR, read_ground_truth
from tasks.recordings import open_recording

# Aria landmark chains for drawing (wrist -> finger joints -> tip), Aria order.
_CHAINS = [
    (5, 6, 7, 0),
    (5, 8, 9, 10, 1),
    (5, 11, 12, 13, 2),
    (5, 14, 15, 16, 3),
    (5, 17, 18, 19, 4),
]


def upright(image: np.ndarray) -> np.ndarray:
    """Aria stores frames rotated 90 degrees counter-clockwise; this is how a person saw them."""
    return cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE)


def write_contact_sheet(
    recording_path: Path, out_png: Path, tiles: int = 12, cols: int = 4
) -> Path:
    """Evenly spaced upright frames in a grid, each labelled with its index and time."""
    recording = open_recording(recording_path)
    n = recording.metadata.num_frames
    wanted = set(np.linspace(0, n - 1, tiles).round().astype(int).tolist())
    t0 = int(recording.frame_timestamps_ns[0])
    images = []
    for frame in recording.iter_frames():
        if frame.index in wanted:
            img = np.ascontiguousarray(upright(frame.image))
            label = f"#{frame.index}  {(frame.timestamp_ns - t0) * 1e-9:.2f} s"
            cv2.putText(img, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
            images.append(img)
    while len(images) % cols:
        images.append(np.zeros_like(images[0]))
    rows = [np.concatenate(images[i : i + cols], axis=1) for i in range(0, len(images), cols)]
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
    return out_png


def write_rrd(recording_path: Path, out_rrd: Path, image_every: int = 3) -> Path:
    """Rerun recording: world camera path, RGB frames (every `image_every`), MPS hand skeletons
    in the world, and ground-truth object positions for synthetic recordings."""
    import rerun as rr

    recording = open_recording(recording_path)
    stamps = recording.frame_timestamps_ns
    T_world_rgb = recording.T_world_rgb(stamps)
    hands = recording.hands(stamps)
    gt = (
        read_ground_truth(recording_path)
        if (Path(recording_path) / GROUND_TRUTH_DIR).is_dir()
        else None
    )
    camera = recording.rgb_calibration
    w, h = (int(v) for v in camera.get_image_size())
    f = float(camera.get_focal_lengths()[0])

    rec = rr.RecordingStream("humanego_preview")
    out_rrd = Path(out_rrd)
    out_rrd.parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(out_rrd))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/camera_path", rr.LineStrips3D([T_world_rgb[:, :3, 3]], radii=0.003), static=True)
    frames = recording.iter_frames()
    for k, t_ns in enumerate(stamps):
        rec.set_time("device_time", duration=np.timedelta64(int(t_ns - stamps[0]), "ns"))
        rec.log(
            "world/camera",
            rr.Transform3D(translation=T_world_rgb[k, :3, 3], mat3x3=T_world_rgb[k, :3, :3]),
        )
        frame = next(frames)
        if k % image_every == 0:
            rec.log("world/camera/image", rr.Pinhole(focal_length=f, width=w, height=h))
            rec.log("world/camera/image", rr.Image(frame.image).compress(jpeg_quality=80))
        for hand_index, side in enumerate(HANDS):
            if hands.valid[k, hand_index]:
                lm = hands.landmarks_world[k, hand_index]
                rec.log(
                    f"world/hands/{side}",
                    rr.LineStrips3D([lm[list(c)] for c in _CHAINS], radii=0.002),
                )
            else:
                rec.log(f"world/hands/{side}", rr.Clear(recursive=False))
        if gt is not None:
            for obj in gt.layout.objects:
                T = gt.array(f"{obj.name}_T_world")[k]
                rec.log(
                    f"world/objects/{obj.name}",
                    rr.Boxes3D(
                        centers=[T[:3, 3]],
                        half_sizes=[np.asarray(obj.size_m) / 2],
                        quaternions=[matrix_to_quat_xyzw(T[:3, :3])],
                        labels=[obj.name],
                    ),
                )
    rec.flush()
    return out_rrd
