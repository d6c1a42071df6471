"""Training data from a Parquet dataset (DESIGN.md 4.4–4.5): batches of observations, action
chunks and auxiliary targets, with the augmentations of appendix F.1.

The per-frame columns are read once into contiguous arrays (images stay JPEG bytes in one
buffer); chunks of K future frames and look-ahead targets are sliced per batch with validity
masks at episode ends. Workers (torch DataLoader, fork) decode and augment whole batches with
OpenCV on uint8 images. A batch's randomness comes from (run seed, epoch, batch index) only,
so every epoch sees fresh augmentations and a resumed run sees the same batches.

Normalisation: action positions are absolute REF positions standardised by the dataset's
mean/std (stats.json), the policy's default; or, with `relative=True`, offsets from the current
hand position (the hand token's REF translation, as the policy sees it), standardised by the
offsets' mean/std over the training frames.
The anchor position by its stats.json mean/std. 6D rotations, grasp, ICT tokens (translations
already divided by 0.5 m) and 2D keypoints (already in [0, 1]) are kept as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import torch

from schemas.constants import (
    ACTION_DIM,
    ACTION_GRASP,
    ACTION_POS,
    ACTION_ROT,
    CHUNK_SIZE,
    MAX_ENTITIES,
    MAX_OBJECTS,
    NUM_TRACE_KEYPOINTS,
    POLICY_FPS,
    POLICY_IMAGE_HEIGHT,
    POLICY_IMAGE_WIDTH,
    POSE9,
    TOKEN_DIM,
    TOKEN_E_T_LH,
    TOKEN_E_T_RH,
    TOKEN_GRASP,
    TOKEN_TRANSLATION_SCALE_M,
)
from schemas.errors import HumanEgoError
from schemas.geometry import matrix_from_rot6d
from storage.datasets import open_dataset
from tasks.policy.config import AugmentConfig

ANCHOR_KEYPOINT = 2  # keypoints_2d order: left gripper, right gripper, anchor object
POS_DIMS = np.r_[ACTION_POS[0], ACTION_POS[1]]  # (6,) position dims of the 20-D action
ROT_DIMS = np.r_[ACTION_ROT[0], ACTION_ROT[1]]  # (12,)
GRASP_DIMS = np.array(ACTION_GRASP)  # (2,)
HAND_POSE_DIMS = tuple(np.r_[ACTION_POS[h], ACTION_ROT[h]] for h in range(2))  # (9,) per hand
_STD_FLOOR_M = 1e-3  # a constant feature must not blow up the normalisation
# Per-step offsets: the first steps' spread is the hand-token state noise (2 mm, AugmentConfig),
# which the network cannot predict; standardised by less, it would dominate the loss.
_STEP_STD_FLOOR_M = 0.01


def hand_positions(ict: np.ndarray) -> np.ndarray:
    """(..., E, 29) ICT tokens -> (..., 2, 3) current left/right hand positions in REF metres."""
    return ict[..., :2, 1:4] * TOKEN_TRANSLATION_SCALE_M


@dataclass(frozen=True)
class Normalizer:
    """Position normalisation of actions (per hand) and of the anchor object's pose.

    Relative (`relative=True`; the policy's default is absolute, `ModelConfig.relative_positions`
    says why; the paper states camera-frame targets without their parameterisation): a chunk's
    positions are offsets from the current hand position, so the network need not copy the
    hand's absolute position through attention, and an error in the first steps of a chunk no
    longer scales with how far the hand is from the dataset mean.
    The offsets are standardised per chunk step: one spread for all 50 steps (the far steps'
    several centimetres) left 12.7 mm of sampling error at step 0, where the true offset is
    zero. Decoded targets are still absolute REF positions.
    """

    # Metres, REF: (K, 2, 3) per chunk step of the offsets (relative), or (2, 3) of positions.
    hand_pos_mean: np.ndarray
    hand_pos_std: np.ndarray
    anchor_pos_mean: np.ndarray  # (3,)
    anchor_pos_std: np.ndarray  # (3,)
    relative: bool  # no default: the one place for it is ModelConfig.relative_positions

    @classmethod
    def for_data(cls, data: PolicyData, relative: bool) -> Normalizer:
        """Anchor statistics from stats.json; hand statistics from stats.json (absolute) or
        from the K-step offsets of the training frames (relative)."""
        stats, file = data.stats, f"dataset {data.dataset_id}: stats.json"
        try:
            action_mean = np.asarray(stats["action"]["mean"], np.float32).ravel()
            action_std = np.asarray(stats["action"]["std"], np.float32).ravel()
            objects = stats["observation.object_poses"]
            object_mean = np.asarray(objects["mean"], np.float32).ravel()
            object_std = np.asarray(objects["std"], np.float32).ravel()
        except KeyError as missing:
            raise HumanEgoError(f"{file}: {missing}: missing (mean and std expected)") from None
        if action_mean.shape != (ACTION_DIM,) or object_mean.shape != (MAX_OBJECTS * POSE9,):
            raise HumanEgoError(f"{file}: action/object_poses stats: wrong length")
        if relative:
            hand_mean, hand_std = _offset_stats(data)
            hand_std = np.maximum(hand_std, _STEP_STD_FLOOR_M)
        else:
            hand_mean, hand_std = (
                action_mean[POS_DIMS],
                np.maximum(action_std[POS_DIMS], _STD_FLOOR_M),
            )
        return cls(
            hand_pos_mean=hand_mean.reshape(*hand_mean.shape[:-1], 2, 3),
            hand_pos_std=hand_std.reshape(*hand_std.shape[:-1], 2, 3),
            anchor_pos_mean=object_mean[:3],
            anchor_pos_std=np.maximum(object_std[:3], _STD_FLOOR_M),
            relative=relative,
        )

    def to_json(self) -> dict:
        out: dict = {k: getattr(self, k) for k in self.__dataclass_fields__}
        return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in out.items()}

    @classmethod
    def from_json(cls, data: dict) -> Normalizer:
        arrays = {k: np.asarray(v, np.float32) for k, v in data.items() if k != "relative"}
        return cls(**arrays, relative=bool(data.get("relative", False)))

    def _origin(self, hands: np.ndarray | None, ndim: int) -> np.ndarray:
        """(..., 1, 6) positions subtracted before standardising: hands (..., 2, 3) or 0."""
        if not self.relative:
            return np.zeros(6, np.float32)
        if hands is None:
            raise ValueError("relative normaliser: the current hand positions are needed")
        origin = hands.reshape(*hands.shape[:-2], 6)
        return origin[..., None, :] if ndim > origin.ndim else origin

    def _hand_stats(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std broadcastable to (..., steps, 6): the first `steps` per-step rows
        (relative), or the one shared row."""
        mean, std = self.hand_pos_mean.reshape(-1, 6), self.hand_pos_std.reshape(-1, 6)
        return mean[:steps], std[:steps]

    def normalise_actions(self, action: np.ndarray, hands: np.ndarray | None = None) -> np.ndarray:
        """(..., K, 20) REF actions, K from step 0 of a chunk -> positions standardised
        (offsets from `hands` (..., 2, 3) when relative), rotations and grasp unchanged."""
        out = action.copy()
        origin = self._origin(hands, action.ndim)
        mean, std = self._hand_stats(action.shape[-2])
        out[..., POS_DIMS] = (action[..., POS_DIMS] - origin - mean) / std
        return out

    def denormalise_actions(
        self, action: np.ndarray, hands: np.ndarray | None = None
    ) -> np.ndarray:
        out = action.copy()
        origin = self._origin(hands, action.ndim)
        mean, std = self._hand_stats(action.shape[-2])
        out[..., POS_DIMS] = action[..., POS_DIMS] * std + mean + origin
        return out


def _offset_stats(data: PolicyData) -> tuple[np.ndarray, np.ndarray]:
    """(K, 6) mean and std per chunk step of action position minus current hand position,
    over every training frame's chunk (inside its episode, hand present)."""
    rows = data.frames("train")
    ahead, valid = data.chunk_rows(rows, CHUNK_SIZE)
    positions = data.action[:, POS_DIMS]
    offsets = positions[ahead] - hand_positions(data.ict[rows]).reshape(-1, 1, 6)
    present = data.action_mask[:, POS_DIMS][ahead] & valid[..., None]
    present &= data.ict_mask[rows][:, None, np.repeat([0, 1], 3)]
    count = np.maximum(present.sum(0), 1)
    mean = (offsets * present).sum(0) / count
    var = (((offsets - mean) ** 2) * present).sum(0) / count
    return mean.astype(np.float32), np.sqrt(var).astype(np.float32)


@dataclass
class PolicyData:
    """The per-frame columns of one dataset, as contiguous arrays sorted by `index`."""

    ict: np.ndarray  # (N, E, 29) float32 tokens
    ict_mask: np.ndarray  # (N, E) bool
    action: np.ndarray  # (N, 20) float32, REF metres / 6D / grasp {0, 1}
    action_mask: np.ndarray  # (N, 20) bool
    anchor_pose: np.ndarray  # (N, 9) float32, the anchor object's pose in REF
    anchor_mask: np.ndarray  # (N,) bool
    keypoints_2d: np.ndarray  # (N, 3, 2) float32 normalised image coordinates
    keypoints_mask: np.ndarray  # (N, 3) bool
    jpeg: np.ndarray  # (total,) uint8, all JPEG bytes back to back
    jpeg_offsets: np.ndarray  # (N + 1,) int64
    episode_end: np.ndarray  # (N,) int64: one past the last row of the frame's episode
    is_val: np.ndarray  # (N,) bool: the frame's episode is in the validation split
    stats: dict
    dataset_id: str

    def __len__(self) -> int:
        return len(self.action)

    def chunk_rows(self, frames: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(B, steps) rows t .. t + steps - 1 of each frame's chunk, clamped to its episode's
        last row, and whether each step is still inside the episode."""
        end = self.episode_end[frames][:, None]
        ahead = frames[:, None] + np.arange(steps)
        return np.minimum(ahead, end - 1), ahead < end

    def frames(self, split: str) -> np.ndarray:
        """Row indices of the frames of the `train` or `val` episodes."""
        rows = np.flatnonzero(self.is_val if split == "val" else ~self.is_val)
        if len(rows) == 0:
            raise HumanEgoError(f"dataset {self.dataset_id}: split {split!r}: no episodes")
        return rows


def _fixed(table: pa.Table, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    column = table.column(name).combine_chunks()
    values = column.flatten().to_numpy(zero_copy_only=False)
    return values.astype(dtype, copy=False).reshape(len(table), *shape)


def _binary(column: pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray]:
    array = column.combine_chunks()
    if array.null_count:
        raise HumanEgoError("frames: column 'observation.image': null image (JPEG expected)")
    offsets_buf, data_buf = array.buffers()[1:3]
    width = np.int64 if pa.types.is_large_binary(array.type) else np.int32
    offsets = np.frombuffer(offsets_buf, width)[array.offset : array.offset + len(array) + 1]
    return np.frombuffer(data_buf, np.uint8), offsets.astype(np.int64)


def load_policy_data(dataset_dir: Path) -> PolicyData:
    """Read a dataset's frames (schema-checked by `open_dataset`) once into `PolicyData`."""
    dataset = open_dataset(dataset_dir)
    frames = dataset.frames.to_table().sort_by("index")
    episodes = dataset.episodes.to_pydict()
    episode_index = frames.column("episode_index").to_numpy()
    n = len(episode_index)
    if n and np.any(np.diff(episode_index) < 0):
        raise HumanEgoError(f"{dataset_dir}: frames: episodes not contiguous in `index` order")
    boundaries = np.flatnonzero(np.diff(episode_index)) + 1
    ends = np.append(boundaries, n)
    starts = np.insert(boundaries, 0, 0)
    episode_end = np.repeat(ends, ends - starts).astype(np.int64)
    split_of = dict(zip(episodes["episode_index"], episodes["split"], strict=True))
    missing = set(np.unique(episode_index).tolist()) - split_of.keys()
    if missing:
        raise HumanEgoError(f"{dataset_dir}/episodes.parquet: episodes {sorted(missing)} missing")
    is_val = np.array([split_of[e] == "val" for e in episode_index], bool)

    jpeg, offsets = _binary(frames.column("observation.image"))
    objects = _fixed(frames, "observation.object_poses", (MAX_OBJECTS, POSE9), np.float32)
    return PolicyData(
        ict=_fixed(frames, "observation.ict", (MAX_ENTITIES, TOKEN_DIM), np.float32),
        ict_mask=_fixed(frames, "observation.ict_mask", (MAX_ENTITIES,), bool),
        action=_fixed(frames, "action", (ACTION_DIM,), np.float32),
        action_mask=_fixed(frames, "action_mask", (ACTION_DIM,), bool),
        anchor_pose=np.ascontiguousarray(objects[:, 0]),
        anchor_mask=_fixed(frames, "observation.object_mask", (MAX_OBJECTS,), bool)[:, 0].copy(),
        keypoints_2d=_fixed(
            frames, "observation.keypoints_2d", (NUM_TRACE_KEYPOINTS, 2), np.float32
        ),
        keypoints_mask=_fixed(
            frames, "observation.keypoints_2d_mask", (NUM_TRACE_KEYPOINTS,), bool
        ),
        jpeg=jpeg,
        jpeg_offsets=offsets,
        episode_end=episode_end,
        is_val=is_val,
        stats={
            k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in dataset.stats.items()
        },
        dataset_id=dataset.info.id,
    )


# --- augmentation helpers (uint8 images, one sample at a time inside a worker) ---------------


def decode_jpeg(data: PolicyData, row: int) -> np.ndarray:
    buf = data.jpeg[data.jpeg_offsets[row] : data.jpeg_offsets[row + 1]]
    image = cv2.imdecode(buf, cv2.IMREAD_COLOR_RGB)
    if image is None or image.shape != (POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH, 3):
        raise HumanEgoError(f"frame row {row}: observation.image: 240x320 RGB JPEG expected")
    return image


_NOISE_OFFSET = 32
_NOISE_BANK: dict[float, np.ndarray] = {}


def _noise_bank(sigma: float) -> np.ndarray:
    """Fixed Gaussian noise (uint8, offset by 32), twice the frame size; random windows of it
    are added, then the offset subtracted: two saturating uint8 ops instead of float noise."""
    if sigma not in _NOISE_BANK:
        rng = np.random.default_rng(12345)
        shape = (2 * POLICY_IMAGE_HEIGHT, 2 * POLICY_IMAGE_WIDTH, 3)
        noise = rng.standard_normal(shape) * sigma * 255 + _NOISE_OFFSET
        _NOISE_BANK[sigma] = np.clip(noise.round(), 0, 2 * _NOISE_OFFSET).astype(np.uint8)
    return _NOISE_BANK[sigma]


def random_crop_box(rng: np.random.Generator, cfg: AugmentConfig) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) in whole pixels of a random resized crop, or the full frame."""
    H, W = POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH
    if rng.random() >= cfg.crop_p:
        return (0, 0, W, H)
    scale = rng.uniform(*cfg.crop_scale)
    ratio = math.exp(rng.uniform(math.log(cfg.crop_ratio[0]), math.log(cfg.crop_ratio[1])))
    w = min(round(W * math.sqrt(scale * ratio)), W)
    h = min(round(H * math.sqrt(scale / ratio)), H)
    return (int(rng.integers(0, W - w + 1)), int(rng.integers(0, H - h + 1)), w, h)


def crop_image(image: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """The box resized back to the full frame (pixel-area convention, as `crop_points`)."""
    x0, y0, w, h = box
    H, W = image.shape[:2]
    if (w, h) == (W, H):
        return image
    return cv2.resize(image[y0 : y0 + h, x0 : x0 + w], (W, H), interpolation=cv2.INTER_LINEAR)


def crop_points(uv: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """Normalised image coordinates (..., 2) after `crop_image` with the same box."""
    x0, y0, w, h = box
    W, H = POLICY_IMAGE_WIDTH, POLICY_IMAGE_HEIGHT
    u = (uv[..., 0] * W - x0) / w
    v = (uv[..., 1] * H - y0) / h
    return np.stack([u, v], axis=-1).astype(np.float32)


_GRAY = np.array([0.299, 0.587, 0.114], np.float32)


def _colour_matrix(hue_deg: float, saturation: float) -> np.ndarray:
    """(3, 3) RGB matrix: hue rotation about the gray axis, saturation scaling away from it.
    A linear stand-in for HSV jitter at a fraction of two colour-space conversions."""
    gray = np.tile(_GRAY, (3, 1))
    a = math.radians(hue_deg)
    axis = np.ones(3) / math.sqrt(3.0)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = math.cos(a) * np.eye(3) + math.sin(a) * cross + (1 - math.cos(a)) * np.outer(axis, axis)
    return (gray + saturation * (rot - gray)).astype(np.float32)


def photometric(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Brightness, contrast, gamma (one LUT), hue and saturation, pixel noise; grayscale."""
    if rng.random() < cfg.photometric_p:
        level = np.arange(256, dtype=np.float32) / 255.0
        gamma = 1.0 + rng.uniform(-cfg.gamma, cfg.gamma)
        contrast = 1.0 + rng.uniform(-cfg.contrast, cfg.contrast)
        brightness = rng.uniform(-cfg.brightness, cfg.brightness)
        level = (level**gamma - 0.5) * contrast + 0.5 + brightness
        image = cv2.LUT(image, np.clip(level * 255.0 + 0.5, 0, 255).astype(np.uint8))
        hue = rng.uniform(-cfg.hue_deg, cfg.hue_deg)
        image = cv2.transform(image, _colour_matrix(hue, rng.uniform(*cfg.saturation)))
        if cfg.pixel_noise > 0:
            bank = _noise_bank(cfg.pixel_noise)
            dy = int(rng.integers(0, POLICY_IMAGE_HEIGHT))
            dx = int(rng.integers(0, POLICY_IMAGE_WIDTH))
            window = bank[dy : dy + POLICY_IMAGE_HEIGHT, dx : dx + POLICY_IMAGE_WIDTH]
            image = cv2.subtract(cv2.add(image, window), _NOISE_OFFSET)
    if rng.random() < cfg.grayscale_p:
        image = cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    return image


def blur_and_erase(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    if rng.random() < cfg.blur_p:
        image = cv2.GaussianBlur(image, (cfg.blur_kernel, cfg.blur_kernel), 0)
    if rng.random() < cfg.erase_p:
        image = image.copy() if not image.flags.writeable else image
        H, W = image.shape[:2]
        for _ in range(int(rng.integers(cfg.erase_holes[0], cfg.erase_holes[1] + 1))):
            area = rng.uniform(*cfg.erase_area) * H * W
            aspect = math.exp(rng.uniform(math.log(0.5), math.log(2.0)))
            h = min(int(math.sqrt(area / aspect)), H)
            w = min(int(math.sqrt(area * aspect)), W)
            y, x = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
            image[y : y + h, x : x + w] = 0
    return image


def _small_rotations(rng: np.random.Generator, shape: tuple[int, ...], sigma_rad: float):
    """(..., 3, 3) rotations about random axes by N(0, sigma) angles (Rodrigues)."""
    w = rng.standard_normal((*shape, 3)) * (sigma_rad / math.sqrt(3.0))
    theta = np.linalg.norm(w, axis=-1, keepdims=True)[..., None]
    k = w / np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), 1e-12)
    K = np.zeros((*shape, 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _move_poses(R: np.ndarray, t: np.ndarray, pose9: np.ndarray, scale: float = 1.0) -> None:
    """In place: (B, ..., 9) poses [translation / scale, 6D] -> T @ pose for (B, 3, 3), (B, 3)."""
    lead = (slice(None),) + (None,) * (pose9.ndim - 2)
    Rb, tb = R[lead], t[lead]
    pose9[..., :3] = (np.einsum("...ij,...j->...i", Rb, pose9[..., :3] * scale) + tb) / scale
    for cols in (slice(3, 6), slice(6, 9)):
        pose9[..., cols] = np.einsum("...ij,...j->...i", Rb, pose9[..., cols])


def shift_ref(
    rng: np.random.Generator,
    cfg: AugmentConfig,
    ict: np.ndarray,
    ict_mask: np.ndarray,
    action: np.ndarray,
    action_mask: np.ndarray,
    anchor: np.ndarray,
    anchor_mask: np.ndarray,
) -> None:
    """In place: one random rigid change of REF per sample (AugmentConfig.ref_shift_m) applied
    to the tokens' REF poses (B, S, E, 29), the actions (B, K, 20) and the anchor poses
    (B, K, 9), each with its mask: absent tokens and actions stay zero, absent anchor poses are
    left as they are."""
    B = len(ict)
    R = _small_rotations(rng, (B,), math.radians(cfg.ref_rotation_deg))
    t = rng.uniform(-cfg.ref_shift_m, cfg.ref_shift_m, (B, 3))
    poses = ict[..., 1:10]
    _move_poses(R, t, poses, TOKEN_TRANSLATION_SCALE_M)
    ict[..., 1:10] = np.where(ict_mask[..., None], poses, 0.0)
    for dims in HAND_POSE_DIMS:
        hand = action[..., dims]
        _move_poses(R, t, hand)
        action[..., dims] = np.where(action_mask[..., dims], hand, 0.0)
    moved = anchor.copy()
    _move_poses(R, t, moved)
    anchor[:] = np.where(anchor_mask[..., None], moved, anchor)


def recover_hands(
    rng: np.random.Generator,
    cfg: AugmentConfig,
    ict: np.ndarray,
    ict_mask: np.ndarray,
    action: np.ndarray,
    action_mask: np.ndarray,
) -> None:
    """In place: recovery labels (AugmentConfig.recovery_p) on the current tokens (B, E, 29)
    and the chunks (B, K, 20) with their mask.

    A chosen hand h, present and open, moves by delta in REF. Its token's REF translation and
    the h-block of every other present entity e (T_e^-1 T_h: translation + R_e^T delta) move
    with it, and h's block for the other hand (- R_h^T delta); the image keeps the true hand.
    Its chunk becomes a return: step k < k_r = ceil(|delta| / (speed / fps)) is the current
    pose shifted by delta (1 - k / k_r); from k_r on the demonstration's pose at step k - k_r.
    Its grasp is not supervised: relabelled open during the return, the close came later at
    every hand near the bread, and the robot hovered there with the close always ahead. The
    other entities' REF poses and every auxiliary target stay as they are.
    """
    B, K = action.shape[:2]
    step_m = cfg.recovery_speed_mps / POLICY_FPS
    k = np.arange(K)
    entities = np.arange(ict.shape[1])
    hand_blocks = (TOKEN_E_T_LH, TOKEN_E_T_RH)
    # Each entity's REF rotation (B, E, 3, 3), once: the moves below change translations only.
    R = matrix_from_rot6d(ict[..., 4:10])
    for h, block in enumerate(hand_blocks):
        dims = HAND_POSE_DIMS[h]
        chosen = (
            ict_mask[:, h]
            & (ict[:, h, TOKEN_GRASP.start] < 0.5)
            & action_mask[:, 0, ACTION_GRASP[h]]
        )
        chosen &= rng.random(B) < cfg.recovery_p
        for b in np.flatnonzero(chosen):
            delta = rng.standard_normal(3) * cfg.recovery_sigma_m
            ict[b, h, 1:4] += delta / TOKEN_TRANSLATION_SCALE_M
            others = ict_mask[b] & (entities != h)
            moved = np.einsum("eji,j->ei", R[b], delta) / TOKEN_TRANSLATION_SCALE_M
            ict[b, others, block.start : block.start + 3] += moved[others]
            if ict_mask[b, 1 - h]:
                other_block = hand_blocks[1 - h]
                ict[b, h, other_block.start : other_block.start + 3] -= moved[h]
            k_r = math.ceil(float(np.linalg.norm(delta)) / step_m)
            source = np.maximum(k - k_r, 0)
            action[b][:, dims] = action[b][source][:, dims]
            action_mask[b][:, dims] = action_mask[b][source][:, dims]
            action_mask[b, :, ACTION_GRASP[h]] = False
            returning = k < k_r
            action[b, returning, ACTION_POS[h]] += delta * (1 - k[returning, None] / max(k_r, 1))


# --- batches ----------------------------------------------------------------------------------


def make_batch(
    data: PolicyData,
    norm: Normalizer,
    frames: np.ndarray,
    rng: np.random.Generator | None,
    cfg: AugmentConfig,
    horizon: int = CHUNK_SIZE,
) -> dict[str, np.ndarray]:
    """Observations at `frames` (B,) with their K-step targets and masks; augmented if `rng`."""
    augment = rng is not None and cfg.enabled
    B = len(frames)
    end = data.episode_end[frames][:, None]  # (B, 1)
    rows, valid = data.chunk_rows(frames, horizon + 1)  # (B, K+1): t .. t+K
    # Sub-step interpolation (appendix F.1 iii): blend each frame with its successor.
    alpha = np.zeros(B, np.float32)
    if augment:
        alpha = np.where(rng.random(B) < cfg.substep_p, rng.random(B), 0.0).astype(np.float32)
    nxt = np.where(alpha[:, None] > 0, np.minimum(rows + 1, end - 1), rows)

    def blend(x: np.ndarray) -> np.ndarray:
        a = alpha.reshape(B, *([1] * (x.ndim)))
        return (1 - a) * x[rows] + a * x[nxt]

    def both(m: np.ndarray) -> np.ndarray:
        return m[rows] & m[nxt]

    K = horizon
    action = blend(data.action)[:, :K]  # (B, K, 20)
    nearer = np.where(alpha[:, None] >= 0.5, nxt, rows)[:, :K]
    action[..., GRASP_DIMS] = data.action[nearer][..., GRASP_DIMS]  # grasp stays binary
    action_mask = both(data.action_mask)[:, :K] & valid[:, :K, None]
    ict_all = blend(data.ict)  # (B, K+1, E, 29)
    ict_mask_all = both(data.ict_mask)
    ict, ict_mask = ict_all[:, 0], ict_mask_all[:, 0]
    kp = blend(data.keypoints_2d)  # (B, K+1, 3, 2)
    kp_mask = both(data.keypoints_mask)
    anchor = blend(data.anchor_pose)[:, :K]  # (B, K, 9)
    anchor_mask = both(data.anchor_mask)[:, :K] & valid[:, :K]

    if augment:
        shift_ref(rng, cfg, ict_all, ict_mask_all, action, action_mask, anchor, anchor_mask)
        ict, ict_mask = ict_all[:, 0], ict_mask_all[:, 0]
        recover_hands(rng, cfg, ict, ict_mask, action, action_mask)
        # Target noise (appendix F.1 ii): 1 mm on positions, 0.5 degrees on rotations.
        action[..., POS_DIMS] += rng.standard_normal((B, K, 6)) * cfg.target_pos_noise_m
        R = _small_rotations(rng, (B, K, 2), math.radians(cfg.target_rot_noise_deg))
        cols = action[..., ROT_DIMS].reshape(B, K, 2, 2, 3)  # hand, column, xyz
        action[..., ROT_DIMS] = np.einsum("bkhij,bkhcj->bkhci", R, cols).reshape(B, K, 12)
        # State-noise injection on the hand tokens (appendix F.1 "Additional tricks").
        hands = ict[:, :2].copy()
        for block in (slice(1, 4), slice(10, 13), slice(19, 22)):
            hands[..., block] += rng.standard_normal(hands[..., block].shape) * cfg.state_noise_pos
        for block in (slice(4, 10), slice(13, 19), slice(22, 28)):
            hands[..., block] += rng.standard_normal(hands[..., block].shape) * cfg.state_noise_rot
        hands[..., 28] += rng.standard_normal(hands[..., 28].shape) * cfg.state_noise_grasp
        # A block that refers to an absent hand stays zero, as the token builder leaves it.
        hands[..., TOKEN_E_T_LH] *= ict_mask[:, None, 0, None]
        hands[..., TOKEN_E_T_RH] *= ict_mask[:, None, 1, None]
        ict[:, :2] = np.where(ict_mask[:, :2, None], hands, ict[:, :2])

    images = np.empty((B, POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH, 3), np.uint8)
    for i, row in enumerate(frames):
        image = decode_jpeg(data, int(row))
        if augment:
            box = random_crop_box(rng, cfg)
            image = blur_and_erase(photometric(crop_image(image, box), rng, cfg), rng, cfg)
            kp[i] = crop_points(kp[i], box)  # the 2D targets move with the image
        images[i] = image

    anchor[..., :3] = (anchor[..., :3] - norm.anchor_pos_mean) / norm.anchor_pos_std
    hands_now = hand_positions(ict).astype(np.float32)  # after state noise: what the model sees
    return {
        "image": images,
        "ict": ict.astype(np.float32),
        "ict_mask": ict_mask,
        "anchor_uv": kp[:, 0, ANCHOR_KEYPOINT].astype(np.float32),
        "anchor_uv_mask": kp_mask[:, 0, ANCHOR_KEYPOINT],
        "hand_pos": hands_now,  # the origin of relative actions
        "action": norm.normalise_actions(action, hands_now).astype(np.float32),
        "action_mask": action_mask,
        "object_motion": anchor.astype(np.float32),
        "object_motion_mask": anchor_mask,
        "trace_2d": kp[:, :K].astype(np.float32),
        "trace_2d_mask": kp_mask[:, :K] & valid[:, :K, None],
        # Latent consistency: the hand tokens K steps ahead.
        "future_hands": ict_all[:, K, :2].astype(np.float32),
        "future_hands_mask": ict_mask_all[:, K, :2] & valid[:, K, None],
    }


class EpochBatches(torch.utils.data.Dataset):
    """Item b = batch b of an epoch: its frames and randomness depend on (seed, epoch, b) only."""

    def __init__(
        self,
        data: PolicyData,
        norm: Normalizer,
        frames: np.ndarray,
        batch_size: int,
        cfg: AugmentConfig,
        seed: int,
        epoch: int,
        train: bool,
    ) -> None:
        self.data, self.norm, self.cfg = data, norm, cfg
        self.seed, self.epoch, self.train = seed, epoch, train
        order = np.random.default_rng([seed, epoch]).permutation(frames) if train else frames
        count = len(order) // batch_size if train else math.ceil(len(order) / batch_size)
        self.batches = [order[b * batch_size : (b + 1) * batch_size] for b in range(count)]

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, b: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, b]) if self.train else None
        batch = make_batch(self.data, self.norm, self.batches[b], rng, self.cfg)
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


def make_loader(batches: EpochBatches, num_workers: int, start: int = 0):
    """Batches `start`, `start + 1`, ... of an epoch, decoded in `num_workers` processes.

    OpenCV's thread pool does not survive fork (a worker that touched it hung): it is cut to
    one thread here, before the workers fork, so every worker runs its ops single-threaded.
    """
    if num_workers:
        cv2.setNumThreads(1)
    return torch.utils.data.DataLoader(
        batches,
        batch_size=None,
        sampler=range(start, len(batches)),
        num_workers=num_workers,
        prefetch_factor=4 if num_workers else None,
        multiprocessing_context="fork" if num_workers else None,
    )


def validation_frames(data: PolicyData, max_samples: int) -> np.ndarray:
    """Evenly spaced validation frames (all of them when there are few)."""
    frames = data.frames("val")
    if len(frames) <= max_samples:
        return frames
    return frames[np.linspace(0, len(frames) - 1, max_samples).round().astype(int)]
