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
from sim_eval.ground_truth import GROUND_TRUTH_DIR, GroundTruth, read_ground_truth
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


def appearance_label(gt: GroundTruth) -> str:
    """What a synthetic recording's appearance preset drew, in one line."""
    look = gt.layout.appearance
    return "appearance: nominal" if look is None else f"appearance: {look.describe()}"


def _contact_sheet(tiles: list[np.ndarray], cols: int) -> np.ndarray:
    tiles = tiles + [np.zeros_like(tiles[0])] * (-len(tiles) % cols)
    rows = [np.concatenate(tiles[i : i + cols], axis=1) for i in range(0, len(tiles), cols)]
    return np.concatenate(rows, axis=0)


def write_preview(
    recording_path: Path, out_dir: Path, tiles: int = 12, cols: int = 4, image_every: int = 3
) -> tuple[Path, Path]:
    """`<name>_preview.png` (evenly spaced upright frames, labelled) and `<name>_preview.rrd`.

    The Rerun recording holds the world camera path and pose, RGB frames (every
    `image_every`), MPS hand skeletons in the world, and ground-truth object boxes for
    synthetic recordings. One decoding pass serves both.
    """
    import rerun as rr

    recording_path = Path(recording_path)
    name = recording_path.stem if recording_path.suffix == ".vrs" else recording_path.name
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    recording = open_recording(recording_path)
    stamps = recording.frame_timestamps_ns
    T_world_rgb = recording.T_world_rgb(stamps)
    hands = recording.hands(stamps)
    synthetic = (recording_path / GROUND_TRUTH_DIR).is_dir()
    gt = read_ground_truth(recording_path) if synthetic else None
    objects = [] if gt is None else [(o, gt.array(f"{o.name}_T_world")) for o in gt.layout.objects]
    camera = recording.rgb_calibration
    w, h = (int(v) for v in camera.get_image_size())
    f = float(camera.get_focal_lengths()[0])
    wanted = set(np.linspace(0, len(stamps) - 1, tiles).round().astype(int).tolist())

    rrd = out_dir / f"{name}_preview.rrd"
    rec = rr.RecordingStream("humanego_preview")
    rec.save(str(rrd))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/camera_path", rr.LineStrips3D([T_world_rgb[:, :3, 3]], radii=0.003), static=True)
    sheet_tiles = []
    for frame in recording.iter_frames():
        k = frame.index
        rec.set_time("device_time", duration=np.timedelta64(int(stamps[k] - stamps[0]), "ns"))
        rec.log(
            "world/camera",
            rr.Transform3D(translation=T_world_rgb[k, :3, 3], mat3x3=T_world_rgb[k, :3, :3]),
        )
        if k % image_every == 0:
            rec.log("world/camera/image", rr.Pinhole(focal_length=f, width=w, height=h))
            rec.log("world/camera/image", rr.Image(frame.image).compress(jpeg_quality=80))
        if k in wanted:
            tile = np.ascontiguousarray(upright(frame.image))
            label = f"#{k}  {(stamps[k] - stamps[0]) * 1e-9:.2f} s"
            cv2.putText(tile, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
            if gt is not None and not sheet_tiles:  # the first tile names the appearance
                cv2.putText(tile, appearance_label(gt), (8, 48), cv2.FONT_HERSHEY_SIMPLEX,
                            0.4, (255, 255, 0), 1)  # fmt: skip
            sheet_tiles.append(tile)
        for hand_index, side in enumerate(HANDS):
            if hands.valid[k, hand_index]:
                lm = hands.landmarks_world[k, hand_index]
                strips = [lm[list(chain)] for chain in _CHAINS]
                rec.log(f"world/hands/{side}", rr.LineStrips3D(strips, radii=0.002))
            else:
                rec.log(f"world/hands/{side}", rr.Clear(recursive=False))
        for obj, poses in objects:
            T = poses[k]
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
    png = out_dir / f"{name}_preview.png"
    cv2.imwrite(str(png), cv2.cvtColor(_contact_sheet(sheet_tiles, cols), cv2.COLOR_RGB2BGR))
    return png, rrd
