"""Pre- and post-processing that training and inference share (LeRobot's processor): the
features declared `Norm.MEAN_STD` (tasks/policy/features.py) standardised by statistics fitted
on a dataset and saved in the checkpoint, and the current hand positions, the origin of
relative actions.

Action positions are absolute REF positions standardised by the dataset's mean/std
(stats.json), the policy's default; or, with `relative=True`, offsets from the current hand
position (the hand token's REF translation, as the policy sees it), standardised by the
offsets' mean/std over the training frames. The anchor's position by its stats.json mean/std.
6D rotations and grasp are kept as they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from schemas.constants import (
    ACTION_DIM,
    ANCHOR_SLOT,
    CHUNK_SIZE,
    HAND_ENTITIES,
    LEFT,
    MAX_OBJECTS,
    POSE9,
    POSE9_POS,
    RIGHT,
    TOKEN_REF_T_E,
    TOKEN_TRANSLATION_SCALE_M,
)
from schemas.errors import HumanEgoError
from tasks.policy.features import POS_DIMS

if TYPE_CHECKING:
    from tasks.policy.data import PolicyData

_STD_FLOOR_M = 1e-3  # a constant feature must not blow up the normalisation
# Per-step offsets: the first steps' spread is the hand-token state noise (2 mm, AugmentConfig),
# which the network cannot predict; standardised by less, it would dominate the loss.
_STEP_STD_FLOOR_M = 0.01


def hand_positions(ict: np.ndarray) -> np.ndarray:
    """(..., E, 29) ICT tokens -> (..., 2, 3) current left/right hand positions in REF metres."""
    return ict[..., HAND_ENTITIES, TOKEN_REF_T_E][..., POSE9_POS] * TOKEN_TRANSLATION_SCALE_M


@dataclass(frozen=True)
class Normalizer:
    """Position normalisation of actions (per hand) and of the anchor object's pose.

    Relative (`relative=True`; the policy's default is absolute, `ModelConfig.relative_positions`
    says why; the paper states camera-frame targets without their parameterisation): a chunk's
    positions are offsets from the current hand position, so the network need not copy the
    hand's absolute position through attention, and an error in the first steps of a chunk no
    longer scales with how far the hand is from the dataset mean.
    The offsets are standardised per chunk step: one spread for all 50 steps (the far steps'
    several centimetres) left a large sampling error at step 0, where the true offset is zero.
    Decoded targets are still absolute REF positions.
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
        lengths = (action_mean.shape, action_std.shape, object_mean.shape, object_std.shape)
        if lengths != ((ACTION_DIM,),) * 2 + ((MAX_OBJECTS * POSE9,),) * 2:
            raise HumanEgoError(f"{file}: action/object_poses stats: wrong length")
        anchor_mean = object_mean.reshape(MAX_OBJECTS, POSE9)[ANCHOR_SLOT, POSE9_POS]
        anchor_std = object_std.reshape(MAX_OBJECTS, POSE9)[ANCHOR_SLOT, POSE9_POS]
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
            anchor_pos_mean=anchor_mean,
            anchor_pos_std=np.maximum(anchor_std, _STD_FLOOR_M),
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
            return np.zeros(len(POS_DIMS), np.float32)
        if hands is None:
            raise ValueError("relative normaliser: the current hand positions are needed")
        origin = hands.reshape(*hands.shape[:-2], len(POS_DIMS))
        return origin[..., None, :] if ndim > origin.ndim else origin

    def _hand_stats(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std broadcastable to (..., steps, 6): the first `steps` per-step rows
        (relative), or the one shared row."""
        mean = self.hand_pos_mean.reshape(-1, len(POS_DIMS))
        std = self.hand_pos_std.reshape(-1, len(POS_DIMS))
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

    def normalise_object_motion(self, pose9: np.ndarray) -> np.ndarray:
        """(..., 9) anchor poses in REF -> position standardised, 6D rotation unchanged."""
        out = pose9.copy()
        out[..., POSE9_POS] = (pose9[..., POSE9_POS] - self.anchor_pos_mean) / self.anchor_pos_std
        return out


def _offset_stats(data: PolicyData) -> tuple[np.ndarray, np.ndarray]:
    """(K, 6) mean and std per chunk step of action position minus current hand position,
    over every training frame's chunk (inside its episode, hand present)."""
    rows = data.frames("train")
    ahead, valid = data.chunk_rows(rows, CHUNK_SIZE)
    positions = data.action[:, POS_DIMS]
    offsets = positions[ahead] - hand_positions(data.ict[rows]).reshape(-1, 1, len(POS_DIMS))
    present = data.action_mask[:, POS_DIMS][ahead] & valid[..., None]
    present &= data.ict_mask[rows][:, None, np.repeat([LEFT, RIGHT], 3)]  # each dim's hand
    count = np.maximum(present.sum(0), 1)
    mean = (offsets * present).sum(0) / count
    var = (((offsets - mean) ** 2) * present).sum(0) / count
    return mean.astype(np.float32), np.sqrt(var).astype(np.float32)
