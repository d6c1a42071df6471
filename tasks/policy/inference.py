"""The inference API the robot controller calls (appendix G.3):

    policy = Policy.load(run_dir_or_checkpoint)
    chunk = policy.plan(Observation(image=rgb, ict=tokens, ict_mask=mask, anchor_uv=uv))

One plan encodes the observation once and integrates 20 Euler steps from a fixed noise: by
default x0 = 0, the centre of the noise distribution; `noise_seed=N` draws it once at load time
as the paper does (appendix G.3). A fixed draw is the same quantile of the policy's conditional
distribution at every cycle, so it is a constant bias in closed loop: the robot drifted
sideways and stopped short of the bread, where from x0 = 0 the plan followed the human motion
and the arm went down to it (docs/results.md, "Plans from x0 = 0").
Positions are denormalised to REF metres, rotations decoded by
normalise-then-Gram–Schmidt, and the grasp is the sampled grasp channel itself, in the {0, 1}
space it was trained in; `closed` applies the 0.6 threshold to that same value.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pydantic import ValidationError

from schemas.constants import ACTION_DIM, HAND_ENTITIES, HANDS
from schemas.errors import HumanEgoError, first_validation_error
from schemas.geometry import matrix_from_rot6d
from tasks.policy.checkpoint import STATE, checkpoint_dir, load_weights, read_state
from tasks.policy.config import PolicyConfig
from tasks.policy.features import (
    GRASP_DIMS,
    INPUT_FEATURES,
    POS_DIMS,
    ROT_DIMS,
    as_batch,
    batch_keys,
)
from tasks.policy.flow_matching import sample_chunk
from tasks.policy.model import Context, PolicyModel
from tasks.policy.processor import Normalizer, hand_positions


@dataclass(frozen=True)
class Observation:
    """One cycle's observation: field `x` is the input feature `observation.x`."""

    image: np.ndarray  # (240, 320, 3) uint8 RGB, the policy image
    ict: np.ndarray  # (MAX_ENTITIES, 29) float32 ICT tokens
    ict_mask: np.ndarray  # (MAX_ENTITIES,) bool
    anchor_uv: np.ndarray | None = None  # (2,) normalised image coords of the anchor, if seen


@dataclass(frozen=True)
class ActionChunk:
    positions: np.ndarray  # (K, 2, 3) metres in REF, left hand first
    rotations: np.ndarray  # (K, 2, 3, 3) in REF
    grasp: np.ndarray  # (K, 2) predicted grasp value, 0 open .. 1 closed (clipped)
    closed: np.ndarray  # (K, 2) bool: grasp > threshold
    hand_mask: np.ndarray  # (2,) bool: the hand's token was present (absent arms hold home)


_INPUTS = batch_keys(INPUT_FEATURES)  # observation.<field> -> (shape, dtype)


def _check(field: str, value: np.ndarray) -> np.ndarray:
    """An `Observation` field against its feature's declared shape, cast to the declared dtype;
    an image must have it already (a float image would be scaled wrongly)."""
    value = np.asarray(value)
    shape, dtype = _INPUTS[f"observation.{field}"]
    if value.shape != shape:
        raise HumanEgoError(f"observation: {field}: expected shape {shape}, got {value.shape}")
    if field == "image" and value.dtype != dtype:
        raise HumanEgoError(f"observation: image: expected uint8 RGB, got {value.dtype}")
    return value.astype(dtype, copy=False)


def _check_weights(file: Path, weights: dict[str, torch.Tensor], model: PolicyModel) -> None:
    """One line for weights that do not fit the model this code builds from the declared
    features and the checkpoint's config, rather than torch's list of mismatches."""
    expected = model.state_dict()
    odd = sorted(expected.keys() ^ weights.keys())
    if odd:
        what = "missing" if odd[0] in expected else "not in this code's model"
        raise HumanEgoError(f"{file}: {odd[0]}: {what} (a checkpoint of another code version?)")
    for name, tensor in expected.items():
        if weights[name].shape != tensor.shape:
            raise HumanEgoError(
                f"{file}: {name}: shape {tuple(weights[name].shape)}, this code's features"
                f" give {tuple(tensor.shape)} (a checkpoint written for other features?)"
            )


class Policy:
    """A trained policy with its EMA weights, normalisation and fixed plan noise."""

    def __init__(
        self,
        model: PolicyModel,
        config: PolicyConfig,
        norm: Normalizer,
        device: torch.device,
        noise_seed: int | None = None,
    ) -> None:
        self.model = model.eval().to(device)
        self.config, self.norm, self.device = config, norm, device
        shape = (1, model.horizon, ACTION_DIM)
        if noise_seed is None:
            self.noise = torch.zeros(shape, device=device)
        else:
            generator = torch.Generator().manual_seed(noise_seed)
            self.noise = torch.randn(shape, generator=generator).to(device)

    @classmethod
    def load(
        cls, path: Path | str, device: str | torch.device = "cpu", noise_seed: int | None = None
    ) -> Policy:
        """Load a run folder or checkpoint folder (the EMA weights); `noise_seed`: see the
        module docstring."""
        folder = checkpoint_dir(Path(path))
        state = read_state(folder)
        try:
            config = PolicyConfig.model_validate(state["config"])
        except ValidationError as error:
            field, message, _ = first_validation_error(error)
            raise HumanEgoError(
                f"{folder / STATE}: config.{field}: {message} (a checkpoint written by another"
                " version of the code?)"
            ) from None
        model = PolicyModel(config.model)
        weights = load_weights(folder, "ema")
        _check_weights(folder / "ema.safetensors", weights, model)
        model.load_state_dict(weights)
        norm = Normalizer.from_json(state["normalizer"])
        return cls(model, config, norm, torch.device(device), noise_seed)

    def inputs(self, obs: Observation) -> dict[str, torch.Tensor]:
        """The input features (tasks/policy/features.py) of one observation, validated."""
        image = _check("image", obs.image)
        ict, mask = _check("ict", obs.ict), _check("ict_mask", obs.ict_mask)
        if not np.isfinite(ict[mask]).all():
            raise HumanEgoError("observation: ict: non-finite values in a valid token")
        seen = obs.anchor_uv is not None
        one = {
            "observation.image": image,
            "observation.ict": ict,
            "observation.ict_mask": mask,
            "observation.anchor_uv": _check("anchor_uv", obs.anchor_uv) if seen else np.zeros(2),
            "observation.anchor_uv_mask": np.array(seen),
            "observation.hand_pos": hand_positions(ict),
        }
        batch = as_batch({k: v[None] for k, v in one.items()}, INPUT_FEATURES)
        return {k: torch.from_numpy(v).to(self.device) for k, v in batch.items()}

    @torch.no_grad()
    def encode(self, obs: Observation) -> Context:
        return self.model.encode_context(self.inputs(obs))

    @torch.no_grad()
    def plan(self, obs: Observation) -> ActionChunk:
        """One K = 50 step bimanual action chunk for the observation."""
        ctx = self.encode(obs)
        chunk = sample_chunk(self.model, ctx, self.noise, self.config.train.euler_steps)
        return self.decode(chunk[0].float().cpu().numpy(), obs)

    def decode(self, chunk: np.ndarray, obs: Observation) -> ActionChunk:
        """(K, 20) normalised chunk planned from `obs` -> REF positions (offsets added to the
        observed hand positions when relative), rotations, grasp values and flags."""
        hands = hand_positions(np.asarray(obs.ict, np.float32))
        actions = self.norm.denormalise_actions(chunk, hands)  # (K, 20)
        per_hand = (len(actions), len(HANDS), -1)
        grasp = np.clip(actions[..., GRASP_DIMS], 0.0, 1.0)
        return ActionChunk(
            positions=actions[..., POS_DIMS].reshape(per_hand).astype(np.float64),
            rotations=matrix_from_rot6d(actions[..., ROT_DIMS].reshape(per_hand)),
            grasp=grasp,
            closed=grasp > self.config.train.grasp_threshold,
            hand_mask=np.asarray(obs.ict_mask[HAND_ENTITIES], bool),
        )
