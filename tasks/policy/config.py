"""Policy and training configuration: the paper's values (appendix I) as `paper`, a CPU profile.

`resolve_config(profile, overrides)` applies `key=value` overrides to any field, nested by dots
(`train.max_steps=100`, `model.region_attention=off`) or by a leaf name that is unique
(`max_steps=100`). Values are parsed as JSON when they parse (numbers, `true`, `null`,
`[0.7, 1.0]`), else validated by pydantic as strings (`on`/`off`, `yes`/`no`); `none` sets None.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from schemas.errors import HumanEgoError
from schemas.overrides import apply_overrides


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class ModelConfig(_Strict):
    """The velocity network and auxiliary heads (appendix F.1, "Network", "Auxiliary heads")."""

    layers: int = Field(6, ge=1)  # decoder layers (appendix I)
    heads: int = Field(8, ge=1)
    width: int = Field(384, ge=8)
    dropout: float = Field(0.05, ge=0.0, lt=1.0)
    ff_mult: int = Field(4, ge=1)
    # Context encoder layers shared by the velocity field and the auxiliary heads. The paper
    # names a shared context encoder without its depth; 2 is our choice.
    encoder_layers: int = Field(2, ge=0)
    patch_size: int = Field(16, ge=4)  # 16x16 patches on 240x320 (appendix I)
    # True: chunk positions as offsets from the current hand position (tasks/policy/processor.
    # Normalizer); False: absolute REF positions. The paper leaves the parameterisation open.
    # Absolute is our default: with offsets, a policy closed wherever along the bread its arm
    # started; with absolute positions the grasp point is nearly the object token's position
    # (docs/results.md, "Position parameterisation").
    relative_positions: bool = False
    use_image: bool = True  # ablation switches (section 4.4)
    use_ict: bool = True
    region_attention: bool = True  # eq. region_attention, appendix F.1 "Additional tricks"
    region_sigma_init: float = Field(0.15, gt=0.0)  # in image heights; learnable
    object_motion: bool = True  # auxiliary heads (section 3.4)
    trace_2d: bool = True
    latent_consistency: bool = True


class LossConfig(_Strict):
    """Loss weights (appendix I, "Losses")."""

    w_pos: float = 5.0
    w_rot: float = 1.0
    w_grasp: float = 10.0
    om_pos: float = 2.5  # lambda_OM = 0.5 w_p on position ...
    om_rot: float = 0.5  # ... and 0.5 w_r on rotation
    trace_2d: float = 20.0  # lambda_2D
    latent_consistency: float = Field(0.5, ge=0.1, le=1.0)  # lambda_LC in [0.1, 1]


class AugmentConfig(_Strict):
    """On-the-fly augmentations (appendix F.1 "Data augmentation", appendix I)."""

    enabled: bool = True
    photometric_p: float = 0.8
    brightness: float = 0.20
    contrast: float = 0.20
    gamma: float = 0.15
    pixel_noise: float = 0.02  # sigma, in units of the full intensity range
    grayscale_p: float = 0.1
    hue_deg: float = 10.0
    saturation: tuple[float, float] = (0.6, 1.4)
    crop_p: float = 0.5
    crop_scale: tuple[float, float] = (0.7, 1.0)
    crop_ratio: tuple[float, float] = (0.9, 1.1)
    blur_p: float = 0.15
    blur_kernel: int = 3
    erase_p: float = 0.5
    erase_holes: tuple[int, int] = (3, 8)
    erase_area: tuple[float, float] = (0.05, 0.20)  # fraction of the frame per hole
    target_pos_noise_m: float = 0.001
    target_rot_noise_deg: float = 0.5
    substep_p: float = 0.5
    # A random rigid change of REF per sample (not in the paper; ours): every REF pose of the
    # sample (tokens, actions, object motion) moves as if the camera had stood up to
    # `ref_shift_m` away along each of its axes, turned by N(0, `ref_rotation_deg`). The
    # hand–object blocks do not change. 45 demonstrations span few REFs; without it a policy
    # read the absolute REF position: on the robot, moving the whole scene 10 cm in REF turned
    # its grasp decision from 0.91 to 0.16 at the same hand–bread geometry.
    ref_shift_m: float = Field(0.10, ge=0.0)
    ref_rotation_deg: float = Field(3.0, ge=0.0)
    # State-noise injection on hand tokens: the paper gives no values; ours, in token units
    # (translations are metres / 0.5, so 0.004 is 2 mm).
    state_noise_pos: float = 0.004
    state_noise_rot: float = 0.01
    state_noise_grasp: float = 0.02
    # Recovery labels (ours, not in the paper; in the spirit of DART, Laskey et al. 2017): with
    # probability `recovery_p` an open hand of a sample is moved by N(0, `recovery_sigma_m`) per
    # axis in REF, every token block that refers to it moving consistently, and its chunk is
    # relabelled as a return: back to the demonstrated pose at `recovery_speed_mps`, then the
    # demonstration, delayed by the return. 45 demonstrations cover the hand's path and little
    # beside it; a robot that drifted 8 cm beside the bread sat there with its grasp open
    # (docs/results.md, "Recovery labels").
    recovery_p: float = Field(0.5, ge=0.0, le=1.0)
    recovery_sigma_m: float = Field(0.02, ge=0.0)
    recovery_speed_mps: float = Field(0.10, gt=0.0)


class TrainConfig(_Strict):
    """Optimisation (appendix I, "Optimization") and run control."""

    lr: float = 1e-4
    weight_decay: float = 0.01  # not in the paper: AdamW's usual value
    warmup_steps: int = 200
    min_lr_ratio: float = 0.05
    batch_size: int = 32
    epochs: int = 400
    max_steps: int | None = None  # stop earlier than `epochs` (and shape the cosine to it)
    time_limit_s: float | None = None  # wall-clock stop; the schedule still follows max_steps
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    seed: int = 0
    num_workers: int = 2
    checkpoint_every_steps: int | None = None  # besides every epoch end and the last step
    eval_every_epochs: int = 1
    val_max_samples: int = 256  # evenly spaced validation frames for the offline metrics
    euler_steps: int = 20  # appendix G.3
    grasp_threshold: float = 0.6  # appendix I, "Grasp probability threshold"
    torch_threads: int | None = None


class PolicyConfig(_Strict):
    profile: str = "paper"
    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    augment: AugmentConfig = AugmentConfig()
    train: TrainConfig = TrainConfig()


# cpu-small: trains on 2 CPU cores in minutes. Coarser 40x40 patches (48 image tokens) keep the
# image stream cheap; the paper profile keeps 16x16.
PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu-small": {
        "model": {
            "layers": 3,
            "heads": 4,
            "width": 128,
            "dropout": 0.0,
            "encoder_layers": 1,
            "patch_size": 40,
        },
        "train": {
            "lr": 1e-3,
            "warmup_steps": 100,
            "batch_size": 32,
            "epochs": 60,
            "ema_decay": 0.995,
            "num_workers": 1,
            # One thread: on a shared 2-core machine OpenMP threads that wait on each other
            # made a step 3-10x slower than one thread (measured).
            "torch_threads": 1,
        },
    },
}


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) else value
    return out


def resolve_config(profile: str, overrides: list[str] | None = None) -> PolicyConfig:
    """The named profile with `key=value` overrides applied."""
    if profile not in PROFILES:
        raise HumanEgoError(f"--profile {profile}: unknown; expected one of {', '.join(PROFILES)}")
    base = PolicyConfig().model_dump()
    config = PolicyConfig.model_validate(_merge(base, {**PROFILES[profile], "profile": profile}))
    return apply_overrides(config, overrides or [])
