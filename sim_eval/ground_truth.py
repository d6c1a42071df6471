"""Ground truth of a synthetic recording (`<recording>/ground_truth/`): only evaluation reads it.

Layout:
    frames.parquet   one row per RGB frame (columns below), world = the true world frame
    scene.json       the SceneLayout (with its articulated joints and its appearance preset's
                     draw, if any), the episode's script facts and the render settings

`render_ground_truth` re-renders chosen frames in the stored (rotated fisheye) image format: a
segmentation image (ids in `scene.json` "segment_ids") and RGB with the human hidden. It is
deterministic from the ground truth alone. The appearance's table, clutter, lights and body
are in these renders; its sensor effects (exposure, blur, vignetting, noise) are not.

Note the MPS files carry noise and a small drift (sim_eval/noise.py), so MPS world and true
world differ by up to `noise.drift_m`; the written trajectory is T_mpsworld_device.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import InvalidRecordingError
from sim_eval.scenes import SceneLayout

GROUND_TRUTH_DIR = "ground_truth"
FRAMES_PARQUET = "frames.parquet"
SCENE_JSON = "scene.json"


def _fixed(width: int) -> pa.DataType:
    return pa.list_(pa.float64(), width)


def frames_schema(object_names: Sequence[str], joint_names: Sequence[str] = ()) -> pa.Schema:
    """frames.parquet: poses as row-major 4x4 (16 floats), landmarks as 21x3 (63, NaN = absent),
    and each articulated joint's position (sim_eval/articulation.py) when the scene has any."""
    fields = [
        pa.field("frame_index", pa.int32()),
        pa.field("timestamp_ns", pa.int64()),  # device time, as in rgb_timestamps.csv
        pa.field("phase", pa.string()),  # walk_in, settle, sweep, manipulation, hold
        pa.field("paper_mode", pa.int8()),  # appendix E.2 code this frame should get
        pa.field("T_world_rgb", _fixed(16)),
        pa.field("T_world_device", _fixed(16)),
    ]
    for side in ("left", "right"):
        fields += [
            pa.field(f"{side}_landmarks_world", _fixed(63)),
            pa.field(f"{side}_elbow_world", _fixed(3)),
            pa.field(f"{side}_shoulder_world", _fixed(3)),
            pa.field(f"{side}_in_view", pa.bool_()),  # palm centre inside the image
            pa.field(f"{side}_landmarks_in_view", pa.int8()),  # of 21
            pa.field(f"{side}_grasp", pa.bool_()),  # pinching an object
        ]
    for name in object_names:
        fields += [
            pa.field(f"{name}_T_world", _fixed(16)),
            pa.field(f"{name}_in_view", pa.bool_()),  # object centre inside the image
        ]
    fields += [pa.field(f"{name}_q", pa.float64()) for name in joint_names]  # rad or m
    return pa.schema(fields)


def write_ground_truth(folder: Path, columns: dict[str, np.ndarray], scene: dict) -> None:
    """Write frames.parquet from per-frame arrays (matrices flattened row-major) and scene.json."""
    out = folder / GROUND_TRUTH_DIR
    out.mkdir(parents=True, exist_ok=True)
    layout = scene["layout"]
    schema = frames_schema(
        [o["name"] for o in layout["objects"]], [j["name"] for j in layout.get("joints", [])]
    )
    arrays = []
    for field in schema:
        values = np.asarray(columns[field.name])
        if pa.types.is_fixed_size_list(field.type):
            flat = values.reshape(len(values), -1).astype(np.float64)
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), flat.shape[1]))
        else:
            arrays.append(pa.array(values.tolist(), type=field.type))
    pq.write_table(pa.Table.from_arrays(arrays, schema=schema), out / FRAMES_PARQUET)
    (out / SCENE_JSON).write_text(json.dumps(scene, indent=2, sort_keys=True) + "\n")


@dataclass(frozen=True)
class GroundTruth:
    """A recording's ground truth, arrays by frame (N = number of RGB frames)."""

    scene: dict
    table: pa.Table

    @property
    def layout(self) -> SceneLayout:
        return SceneLayout.model_validate(self.scene["layout"])

    @property
    def appearance_preset(self) -> str:
        """The appearance preset (sim_eval/appearance.py); a nominal layout records none."""
        look = self.layout.appearance
        return "nominal" if look is None else look.preset

    @property
    def segment_ids(self) -> dict[str, int]:
        return self.scene["segment_ids"]

    def array(self, column: str) -> np.ndarray:
        """A column as numpy: (N, 4, 4) poses, (N, 21, 3) landmarks, (N, 3) points, (N,) else."""
        col = self.table.column(column).combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            flat = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), -1)
            width = flat.shape[1]
            shape = {16: (4, 4), 63: (21, 3), 3: (3,)}[width]
            return flat.reshape(len(col), *shape)
        return col.to_numpy(zero_copy_only=False)


def read_ground_truth(recording: Path) -> GroundTruth:
    folder = Path(recording) / GROUND_TRUTH_DIR
    try:
        scene = json.loads((folder / SCENE_JSON).read_text())
        table = pq.read_table(folder / FRAMES_PARQUET)
    except FileNotFoundError as e:
        raise InvalidRecordingError(
            Path(e.filename), "file", "present (a synthetic recording's ground truth)"
        ) from None
    return GroundTruth(scene=scene, table=table)


@dataclass(frozen=True)
class GroundTruthImages:
    frame_indices: np.ndarray  # (F,)
    segmentation: np.ndarray  # (F, H, W) uint8 ids, stored (rotated fisheye) orientation
    rgb_without_human: np.ndarray  # (F, H, W, 3) uint8, same orientation
    segment_ids: dict[str, int]


def render_ground_truth(recording: Path, frame_indices: Sequence[int]) -> GroundTruthImages:
    """Segmentation and human-free RGB of chosen frames, from ground truth alone."""
    from sim_eval.head_camera import HeadCameraRenderer
    from sim_eval.tasks import get_task

    gt = read_ground_truth(recording)
    render = gt.scene["render"]
    calibration_json = (Path(recording) / "device_calibration.json").read_text()
    renderer = HeadCameraRenderer(
        get_task(gt.layout.task),
        gt.layout,
        calibration_json,
        render["width"],
        render["render_size"],
        render["fovy_deg"],
    )
    names = [o.name for o in gt.layout.objects]
    T_rgb = gt.array("T_world_rgb")
    hands = {
        side: (
            gt.array(f"{side}_landmarks_world"),
            gt.array(f"{side}_elbow_world"),
            gt.array(f"{side}_shoulder_world"),
        )
        for side in ("left", "right")
    }
    objects = {n: gt.array(f"{n}_T_world") for n in names}
    joints = {j.name: gt.array(f"{j.name}_q") for j in gt.layout.joints}
    segs, rgbs = [], []
    try:
        for k in frame_indices:
            renderer.set_state(
                T_rgb[k],
                {side: tuple(a[k] for a in arrays) for side, arrays in hands.items()},
                {n: poses[k] for n, poses in objects.items()},
                {n: q[k] for n, q in joints.items()},
            )
            segs.append(renderer.render_segmentation())
            rgbs.append(renderer.render_rgb(human=False))
    finally:
        renderer.close()
    return GroundTruthImages(
        frame_indices=np.asarray(frame_indices, dtype=np.int64),
        segmentation=np.stack(segs),
        rgb_without_human=np.stack(rgbs),
        segment_ids=gt.segment_ids,
    )
