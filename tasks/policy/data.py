"""Training data from a Parquet dataset (DESIGN.md 4.4–4.5): batches of observations, action
chunks and auxiliary targets, with the augmentations of appendix F.1.

The per-frame columns are read once into contiguous arrays (images stay JPEG bytes in one
buffer); chunks of K future frames and look-ahead targets are sliced per batch with validity
masks at episode ends. Workers (torch DataLoader, fork) decode and augment whole batches with
OpenCV on uint8 images. A batch's randomness comes from (run seed, epoch, batch index) only,
so every epoch sees fresh augmentations and a resumed run sees the same batches.

A batch holds exactly the features of tasks/policy/features.py, normalised by
tasks/policy/processor.py.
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
    ANCHOR_SLOT,
    CHUNK_SIZE,
    HAND_ENTITIES,
    LEFT,
    MAX_ENTITIES,
    MAX_OBJECTS,
    NUM_TRACE_KEYPOINTS,
    POLICY_FPS,
    POLICY_IMAGE_HEIGHT,
    POLICY_IMAGE_WIDTH,
    POSE9,
    POSE9_POS,
    POSE9_ROT6D,
    RIGHT,
    TOKEN_DIM,
    TOKEN_E_T_LH,
    TOKEN_E_T_RH,
    TOKEN_GRASP,
    TOKEN_REF_T_E,
    TOKEN_TRANSLATION_SCALE_M,
    TRACE_ANCHOR,
)
from schemas.errors import HumanEgoError
from schemas.geometry import matrix_from_rot6d
from storage.datasets import open_dataset
from tasks.policy.config import AugmentConfig
from tasks.policy.features import GRASP_DIMS, HAND_POSE_DIMS, POS_DIMS, ROT_DIMS, as_batch
from tasks.policy.processor import Normalizer, hand_positions

_TOKEN_POSES = (TOKEN_REF_T_E, TOKEN_E_T_LH, TOKEN_E_T_RH)  # a token's three pose-9 blocks


def _part(block: slice, part: slice) -> slice:
    """The columns of `part` (POSE9_POS or POSE9_ROT6D) of a token's pose-9 `block`."""
    return slice(block.start + part.start, block.start + part.stop)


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
    object_mask = _fixed(frames, "observation.object_mask", (MAX_OBJECTS,), bool)
    return PolicyData(
        ict=_fixed(frames, "observation.ict", (MAX_ENTITIES, TOKEN_DIM), np.float32),
        ict_mask=_fixed(frames, "observation.ict_mask", (MAX_ENTITIES,), bool),
        action=_fixed(frames, "action", (ACTION_DIM,), np.float32),
        action_mask=_fixed(frames, "action_mask", (ACTION_DIM,), bool),
        anchor_pose=np.ascontiguousarray(objects[:, ANCHOR_SLOT]),
        anchor_mask=object_mask[:, ANCHOR_SLOT].copy(),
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


@dataclass(frozen=True)
class ImageAugment:
    """One sample's image augmentation, drawn apart from the pixel work: a DDP rank draws its
    whole batch's (the stream a 1-process run draws) and applies only its own rows'."""

    box: tuple[int, int, int, int]  # random_crop_box
    levels: np.ndarray | None  # (256,) uint8 LUT: brightness, contrast, gamma; None: no colour
    colour: np.ndarray | None  # (3, 3) hue and saturation (_colour_matrix)
    noise_at: tuple[int, int] | None  # (dy, dx): the window of the pixel-noise bank
    grayscale: bool
    blur: bool
    holes: tuple[tuple[int, int, int, int], ...]  # (y, x, h, w) erased rectangles


def draw_image_augment(rng: np.random.Generator, cfg: AugmentConfig) -> ImageAugment:
    """Crop box; brightness, contrast, gamma, hue, saturation, pixel noise; grayscale; blur;
    erased holes: every draw of one sample, in one fixed order."""
    H, W = POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH
    box = random_crop_box(rng, cfg)
    levels = colour = noise_at = None
    if rng.random() < cfg.photometric_p:
        level = np.arange(256, dtype=np.float32) / 255.0
        gamma = 1.0 + rng.uniform(-cfg.gamma, cfg.gamma)
        contrast = 1.0 + rng.uniform(-cfg.contrast, cfg.contrast)
        brightness = rng.uniform(-cfg.brightness, cfg.brightness)
        level = (level**gamma - 0.5) * contrast + 0.5 + brightness
        levels = np.clip(level * 255.0 + 0.5, 0, 255).astype(np.uint8)
        hue = rng.uniform(-cfg.hue_deg, cfg.hue_deg)
        colour = _colour_matrix(hue, rng.uniform(*cfg.saturation))
        if cfg.pixel_noise > 0:
            noise_at = (int(rng.integers(0, H)), int(rng.integers(0, W)))
    grayscale = bool(rng.random() < cfg.grayscale_p)
    blur = bool(rng.random() < cfg.blur_p)
    holes = []
    if rng.random() < cfg.erase_p:
        for _ in range(int(rng.integers(cfg.erase_holes[0], cfg.erase_holes[1] + 1))):
            area = rng.uniform(*cfg.erase_area) * H * W
            aspect = math.exp(rng.uniform(math.log(0.5), math.log(2.0)))
            h = min(int(math.sqrt(area / aspect)), H)
            w = min(int(math.sqrt(area * aspect)), W)
            holes.append((int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1)), h, w))
    return ImageAugment(box, levels, colour, noise_at, grayscale, blur, tuple(holes))


def augment_image(image: np.ndarray, aug: ImageAugment, cfg: AugmentConfig) -> np.ndarray:
    """`aug` applied to a decoded frame: crop, one LUT and one colour transform, saturating
    uint8 noise from a fixed bank, grayscale, blur, holes."""
    image = crop_image(image, aug.box)
    if aug.levels is not None:
        image = cv2.transform(cv2.LUT(image, aug.levels), aug.colour)
        if aug.noise_at is not None:
            dy, dx = aug.noise_at
            window = _noise_bank(cfg.pixel_noise)[
                dy : dy + POLICY_IMAGE_HEIGHT, dx : dx + POLICY_IMAGE_WIDTH
            ]
            image = cv2.subtract(cv2.add(image, window), _NOISE_OFFSET)
    if aug.grayscale:
        image = cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    if aug.blur:
        image = cv2.GaussianBlur(image, (cfg.blur_kernel, cfg.blur_kernel), 0)
    if aug.holes:
        image = image.copy() if not image.flags.writeable else image
        for y, x, h, w in aug.holes:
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
    p = pose9[..., POSE9_POS]
    pose9[..., POSE9_POS] = (np.einsum("...ij,...j->...i", Rb, p * scale) + tb) / scale
    rot6d = pose9[..., POSE9_ROT6D]  # a view: its two columns are rotated in place
    for cols in (slice(0, 3), slice(3, 6)):
        rot6d[..., cols] = np.einsum("...ij,...j->...i", Rb, rot6d[..., cols])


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
    poses = ict[..., TOKEN_REF_T_E]
    _move_poses(R, t, poses, TOKEN_TRANSLATION_SCALE_M)
    ict[..., TOKEN_REF_T_E] = np.where(ict_mask[..., None], poses, 0.0)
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
    R = matrix_from_rot6d(ict[..., _part(TOKEN_REF_T_E, POSE9_ROT6D)])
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
            ict[b, h, _part(TOKEN_REF_T_E, POSE9_POS)] += delta / TOKEN_TRANSLATION_SCALE_M
            others = ict_mask[b] & (entities != h)
            moved = np.einsum("eji,j->ei", R[b], delta) / TOKEN_TRANSLATION_SCALE_M
            ict[b, others, _part(block, POSE9_POS)] += moved[others]
            if ict_mask[b, 1 - h]:
                ict[b, h, _part(hand_blocks[1 - h], POSE9_POS)] -= moved[h]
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
    share: slice = slice(None),
) -> dict[str, np.ndarray]:
    """The features (tasks/policy/features.py) at `frames` (B,): observations with their K-step
    targets and masks; augmented if `rng`. Only the rows in `share` come back (a DDP rank's,
    tasks/policy/distributed.py), each exactly as in the whole batch: every draw is made for
    all B samples, in one order, and only those rows' images are decoded."""
    augment = rng is not None and cfg.enabled
    B = len(frames)
    end = data.episode_end[frames][:, None]  # (B, 1)
    K = CHUNK_SIZE
    rows, valid = data.chunk_rows(frames, K + 1)  # (B, K+1): t .. t+K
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
        action[..., POS_DIMS] += rng.standard_normal((B, K, len(POS_DIMS))) * cfg.target_pos_noise_m
        R = _small_rotations(rng, (B, K, 2), math.radians(cfg.target_rot_noise_deg))
        cols = action[..., ROT_DIMS].reshape(B, K, 2, 2, 3)  # hand, column, xyz
        rotated = np.einsum("bkhij,bkhcj->bkhci", R, cols)
        action[..., ROT_DIMS] = rotated.reshape(B, K, len(ROT_DIMS))
        # State-noise injection on the hand tokens (appendix F.1 "Additional tricks").
        hands = ict[:, HAND_ENTITIES].copy()
        for part, sigma in ((POSE9_POS, cfg.state_noise_pos), (POSE9_ROT6D, cfg.state_noise_rot)):
            for block in _TOKEN_POSES:
                cols = _part(block, part)
                hands[..., cols] += rng.standard_normal(hands[..., cols].shape) * sigma
        grasp = hands[..., TOKEN_GRASP]
        hands[..., TOKEN_GRASP] += rng.standard_normal(grasp.shape) * cfg.state_noise_grasp
        # A block that refers to an absent hand stays zero, as the token builder leaves it.
        hands[..., TOKEN_E_T_LH] *= ict_mask[:, None, LEFT, None]
        hands[..., TOKEN_E_T_RH] *= ict_mask[:, None, RIGHT, None]
        ict[:, HAND_ENTITIES] = np.where(
            ict_mask[:, HAND_ENTITIES, None], hands, ict[:, HAND_ENTITIES]
        )

    mine = range(B)[share]
    images = np.empty((len(mine), POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH, 3), np.uint8)
    for i, row in enumerate(frames):
        aug = draw_image_augment(rng, cfg) if augment else None
        if i not in mine:
            continue
        image = decode_jpeg(data, int(row))
        if aug is not None:
            image = augment_image(image, aug, cfg)
            kp[i] = crop_points(kp[i], aug.box)  # the 2D targets move with the image
        images[i - mine.start] = image

    hands_now = hand_positions(ict)  # after state noise: what the model sees
    whole = {
        "observation.ict": ict,
        "observation.ict_mask": ict_mask,
        "observation.anchor_uv": kp[:, 0, TRACE_ANCHOR],
        "observation.anchor_uv_mask": kp_mask[:, 0, TRACE_ANCHOR],
        "observation.hand_pos": hands_now,
        "action": norm.normalise_actions(action, hands_now),
        "action_mask": action_mask,
        "object_motion": norm.normalise_object_motion(anchor),
        "object_motion_mask": anchor_mask,
        "trace_2d": kp[:, :K],
        "trace_2d_mask": kp_mask[:, :K] & valid[:, :K, None],
        "future_hands": ict_all[:, K, HAND_ENTITIES],
        "future_hands_mask": ict_mask_all[:, K, HAND_ENTITIES] & valid[:, K, None],
    }
    return as_batch({"observation.image": images} | {k: v[share] for k, v in whole.items()})


class EpochBatches(torch.utils.data.Dataset):
    """Item b = batch b of an epoch: its frames and randomness depend on (seed, epoch, b) only;
    the `share` of each one's rows (make_batch) is a DDP rank's."""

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
        share: slice = slice(None),
    ) -> None:
        self.data, self.norm, self.cfg, self.share = data, norm, cfg, share
        self.seed, self.epoch, self.train = seed, epoch, train
        order = np.random.default_rng([seed, epoch]).permutation(frames) if train else frames
        count = len(order) // batch_size if train else math.ceil(len(order) / batch_size)
        self.batches = [order[b * batch_size : (b + 1) * batch_size] for b in range(count)]

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, b: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, b]) if self.train else None
        batch = make_batch(self.data, self.norm, self.batches[b], rng, self.cfg, self.share)
        return {k: torch.from_numpy(v) for k, v in batch.items()}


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
