"""The policy's features, declared once (LeRobot's habit): every key of a batch with its
per-sample shape, dtype and normalisation. `data.make_batch` builds training batches of exactly
these keys and `inference.Policy` builds a plan's input from the same `INPUT_FEATURES`; the
network and the losses read them by these names.

An observation that is a dataset column at the current frame keeps the column's name
(`observation.ict`), so one name means one thing from the Parquet file to the network. A
feature with a mask has it beside it as `<name>_mask` (bool, True where the value is valid).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from schemas.constants import (
    ACTION_DIM,
    ACTION_GRASP,
    ACTION_POS,
    ACTION_ROT,
    CHUNK_SIZE,
    HANDS,
    MAX_ENTITIES,
    NUM_TRACE_KEYPOINTS,
    POLICY_IMAGE_HEIGHT,
    POLICY_IMAGE_WIDTH,
    POSE9,
    TOKEN_DIM,
)


class Norm(StrEnum):
    """How a feature is brought to O(1) for the network."""

    IDENTITY = "identity"  # already O(1): tokens (translations / 0.5 m), 6D, grasp, [0, 1] uv
    MEAN_STD = "mean_std"  # positions standardised by dataset statistics (processor.Normalizer)
    IMAGE = "image"  # uint8 RGB, standardised inside the network by IMAGE_MEAN and IMAGE_STD


IMAGE_MEAN, IMAGE_STD = 0.45, 0.25  # of [0, 1] pixel values


@dataclass(frozen=True)
class Feature:
    shape: tuple[int, ...]  # per sample
    dtype: type[np.generic]
    norm: Norm
    mask: tuple[int, ...] | None = None  # the shape of `<name>_mask`; None: always valid


INPUT_FEATURES: dict[str, Feature] = {
    "observation.image": Feature(
        (POLICY_IMAGE_HEIGHT, POLICY_IMAGE_WIDTH, 3), np.uint8, Norm.IMAGE
    ),
    "observation.ict": Feature(
        (MAX_ENTITIES, TOKEN_DIM), np.float32, Norm.IDENTITY, mask=(MAX_ENTITIES,)
    ),
    # The anchor's normalised image position, the centre of region attention, if seen.
    "observation.anchor_uv": Feature((2,), np.float32, Norm.IDENTITY, mask=()),
    # REF metres, from the hand tokens: the origin of relative actions. The processor reads it
    # (`processor.Normalizer`), the network does not.
    "observation.hand_pos": Feature((len(HANDS), 3), np.float32, Norm.IDENTITY),
}

OUTPUT_FEATURES: dict[str, Feature] = {
    "action": Feature(
        (CHUNK_SIZE, ACTION_DIM), np.float32, Norm.MEAN_STD, mask=(CHUNK_SIZE, ACTION_DIM)
    ),
    # Auxiliary targets (section 3.4): the anchor's REF pose over the chunk, ...
    "object_motion": Feature((CHUNK_SIZE, POSE9), np.float32, Norm.MEAN_STD, mask=(CHUNK_SIZE,)),
    # ... the 2D trace of the grippers and the anchor, ...
    "trace_2d": Feature(
        (CHUNK_SIZE, NUM_TRACE_KEYPOINTS, 2),
        np.float32,
        Norm.IDENTITY,
        mask=(CHUNK_SIZE, NUM_TRACE_KEYPOINTS),
    ),
    # ... and the hand tokens K frames ahead (latent consistency).
    "future_hands": Feature((len(HANDS), TOKEN_DIM), np.float32, Norm.IDENTITY, mask=(len(HANDS),)),
}

FEATURES = INPUT_FEATURES | OUTPUT_FEATURES

# The layout of the action feature's 20 dims, as index arrays for fancy indexing.
POS_DIMS = np.r_[ACTION_POS[0], ACTION_POS[1]]  # (6,) left then right hand xyz
ROT_DIMS = np.r_[ACTION_ROT[0], ACTION_ROT[1]]  # (12,)
GRASP_DIMS = np.array(ACTION_GRASP)  # (2,)
HAND_POSE_DIMS = tuple(np.r_[ACTION_POS[h], ACTION_ROT[h]] for h in range(len(HANDS)))  # (9,)


def batch_keys(features: dict[str, Feature]) -> dict[str, tuple[tuple[int, ...], type]]:
    """Every key a batch of `features` holds, masks included, with its per-sample shape and
    dtype."""
    keys: dict[str, tuple[tuple[int, ...], type]] = {}
    for name, feature in features.items():
        keys[name] = (feature.shape, feature.dtype)
        if feature.mask is not None:
            keys[f"{name}_mask"] = (feature.mask, np.bool_)
    return keys


def as_batch(
    values: dict[str, np.ndarray], features: dict[str, Feature] = FEATURES
) -> dict[str, np.ndarray]:
    """`values` (B, ...) as a batch of `features`: exactly the declared keys, each a fresh
    contiguous array of its declared dtype and shape (never a view of the dataset or of the
    caller's observation); anything else is a bug of the caller."""
    keys = batch_keys(features)
    if values.keys() != keys.keys():
        raise ValueError(f"batch keys {sorted(values)} are not the declared {sorted(keys)}")
    batch = {}
    for key, (shape, dtype) in keys.items():
        value = np.array(values[key], dtype, order="C")
        if value.shape[1:] != shape:
            raise ValueError(f"batch {key}: shape {value.shape}, declared (B, *{shape})")
        batch[key] = value
    return batch
