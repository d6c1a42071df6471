"""A scripted human demonstration: head-camera timeline, hand motion and object motion.

Everything is a function of time, so the same script is sampled at RGB frame times, at SLAM
frame times (hand tracking) and at 1 kHz (the closed-loop trajectory). The timeline follows the
paper: walk in, a 1-2 s scene sweep with the scene static (appendix E.1, a pan or a walk-in),
standing still while manipulating (E.2's MANIP: head below 0.03 m/s and 0.15 rad/s), and a final
hold of at least 30 frames (E.2's FINISHED). The motion primitives here (`walk_in_and_sweep`,
`HandScript`'s rest, move and pause, `finish_demonstration`) are shared; a task's script
(`SimTask.script`, e.g. sim_eval/tasks/serve_bread.py) strings them into its steps.
A single-arm task scripts the right hand; a bimanual one (sim_eval/tasks/water_flowers.py)
scripts the left hand too (`HandScript(side="left")`, `SecondHand`): the mirrored hand model,
its own keys and tremor, on the same head timeline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field, model_validator
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation, Slerp

from schemas.geometry import gram_schmidt, invert_T, make_T, transform_points
from sim_eval.articulation import chain_motion, coupled_positions, hinge_angle
from sim_eval.human import (
    Body,
    hand_landmarks_local,
    landmarks_world,
    opening_for_tip_distance,
)
from sim_eval.scenes import ObjectLayout, SceneLayout, uniform
from tasks.objects import SweepParams
from tasks.retarget import RetargetParams, grasp_from_landmarks

PHASES = ("walk_in", "settle", "sweep", "manipulation", "hold")
# The paper's phase codes (appendix E.2) each timeline phase should be detected as.
PAPER_MODE = {"walk_in": 1, "settle": 3, "sweep_pan": 2, "sweep_walk": 1, "manipulation": 0,
              "hold": 4}  # fmt: skip

Range = tuple[float, float]

# The objects stage triangulates from the camera's travel in a window before the first
# manipulation frame (tasks/objects.py, appendix E.1); every sweep travels this multiple of the
# stage's minimum baseline, so that no episode is rejected for lack of parallax.
OBJECT_SWEEP = SweepParams()
SWEEP_BASELINE_MARGIN = 1.5
# Phase detection (appendix E.2) enters MANIP about 0.7 s after the head comes to rest (the
# 15-frame stop hold and half the 10-frame buffer at 30 fps); the sweep and the settle after
# it must fit in the stage's window together with this delay.
MANIP_ENTRY_DELAY_S = 1.0


class TimelineParams(BaseModel):
    """Head-camera timeline (appendix E.1, E.2); each range is sampled per episode."""

    walk_in_s: Range = (2.0, 3.0)
    walk_in_distance_m: Range = (0.8, 1.3)
    settle_s: Range = (0.5, 0.8)
    sweep_s: Range = (1.2, 2.0)  # E.1: about 1-2 s, 30-60 frames
    sweep_pan_deg: Range = (12.0, 18.0)  # half amplitude of the left-to-right pan
    # The body's sidestep under the pan: its parallax is what the objects stage triangulates
    # from; below 0.06 m the pan stays a rotation (E.2's ROTATE: under 0.08 m/s).
    sweep_pan_step_m: Range = (0.045, 0.06)
    sweep_walk_m: Range = (0.18, 0.3)  # the forward walk-in variant of the sweep
    walk_sweep_probability: float = 0.3
    hold_s: Range = (1.5, 2.2)  # E.2: FINISHED after >= 30 frames of trailing stop
    eye_height_above_table_m: Range = (0.58, 0.72)  # leaning over the table
    stand_distance_m: Range = (0.10, 0.20)  # eye behind the table front edge
    # Small natural head motion while standing: far below E.2's 0.03 m/s and 0.15 rad/s.
    head_sway_m: float = 0.002
    head_sway_deg: float = 0.5

    @model_validator(mode="after")
    def _sweep_gives_parallax(self) -> TimelineParams:
        """Refuse a timeline whose sweep the objects stage could reject (see OBJECT_SWEEP)."""
        need_m = SWEEP_BASELINE_MARGIN * OBJECT_SWEEP.min_baseline_m
        for name in ("sweep_pan_step_m", "sweep_walk_m"):
            if getattr(self, name)[0] < need_m:
                raise ValueError(
                    f"{name}: lower bound {getattr(self, name)[0]} m is under {need_m:.3f} m, "
                    f"{SWEEP_BASELINE_MARGIN} x the objects stage's min_baseline_m"
                )
        window_s = self.sweep_s[1] + self.settle_s[1] + MANIP_ENTRY_DELAY_S
        if window_s > OBJECT_SWEEP.max_duration_s:
            raise ValueError(
                f"sweep_s, settle_s: the longest sweep, settle and MANIP entry take {window_s:.1f}"
                f" s, more than the objects stage's {OBJECT_SWEEP.max_duration_s} s window"
            )
        return self


# How far above retargeting's closed threshold the resting hand's opening must stay.
REST_OPEN_MARGIN = 0.1


class HandParams(BaseModel):
    """Human variability of a pick-and-place hand motion (set on Serve Bread, appendix D.2)."""

    speed_scale: Range = (0.8, 1.25)
    transport_speed_mps: Range = (0.06, 0.09)  # slow enough to stay MANIP (E.2: 0.15 m/s)
    # The pre-grasp hover before the final descent. The robot starts anywhere above the anchor
    # (appendix D.2; sim_eval/env.py EnvParams: the EE point 9.5-15.5 cm up, within 5 cm
    # sideways, the jaw up to 50 degrees off), so the demonstrations hover over the same region,
    # from every side, with a yaw error the hand corrects on the way down: a policy trained
    # only on approaches from the person's side overshot a robot that starts behind the object
    # and stopped there.
    approach_height_m: Range = (0.08, 0.18)
    pre_grasp_offset_m: float = Field(0.05, ge=0)  # square half-size around the grasp point
    pre_grasp_yaw_deg: float = Field(40.0, ge=0)  # uniform yaw error at the hover
    # Where along its long axis an elongated object is pinched, from its centre: people do not aim
    # for the exact middle, and a robot that arrives off-centre must still read as at the grasp.
    grasp_along_axis_m: float = Field(0.03, ge=0)
    lift_height_m: Range = (0.08, 0.13)
    approach_via_jitter_m: float = 0.05
    grasp_yaw_jitter_deg: float = 12.0
    finger_pitch_deg: Range = (20.0, 40.0)  # fingers lean forward from vertical
    place_offset_m: float = 0.03  # release point around the target's centre
    place_yaw_deg: Range = (-25.0, 25.0)
    squeeze: Range = (0.9, 1.0)  # tip distance at grasp as a fraction of the object's width
    tremor_m: float = 0.0006  # 7-11 Hz physiological tremor
    wander_m: float = 0.0015  # slow drift of the hand while holding a pose
    # The relaxed hand before reaching and after retracting. It must retarget to an OPEN
    # gripper: at 0.7 the tips were 6.65 cm apart, under retargeting's 7 cm closed line, so
    # idle frames were labelled closed and a policy learned to close the gripper when idle.
    rest_opening: float = 0.85

    @model_validator(mode="after")
    def _rest_hand_reads_open(self) -> HandParams:
        retarget = RetargetParams()
        g = float(
            grasp_from_landmarks(
                hand_landmarks_local(self.rest_opening), retarget.d_min_m, retarget.d_max_m
            )
        )
        if g < retarget.closed_below + REST_OPEN_MARGIN:
            raise ValueError(
                f"rest_opening: {self.rest_opening} retargets to a gripper opening of {g:.2f}; "
                f"at least {retarget.closed_below + REST_OPEN_MARGIN:.2f} (open) expected"
            )
        return self


class DemoParams(BaseModel):
    timeline: TimelineParams = TimelineParams()
    hand: HandParams = HandParams()


@dataclass(frozen=True)
class HeadKey:
    t: float
    pos: np.ndarray  # (3,) eye position
    ypr: np.ndarray  # (3,) yaw (left +), pitch (up +), roll, radians


@dataclass(frozen=True)
class HandKey:
    t: float
    T_world_pinch: np.ndarray  # (4, 4)
    opening: float
    # The segment that ends here runs at constant speed instead of minimum jerk: keys along a
    # path (a crank's circle) that the hand follows without stopping at each one.
    linear: bool = False


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    # Clipped again: near s = 1 the polynomial can round to 1 + 1 ulp, which Slerp rejects.
    return np.clip(s**3 * (10 - 15 * s + 6 * s**2), 0.0, 1.0)


def _view_rotation(ypr: np.ndarray) -> np.ndarray:
    """(..., 3, 3) R_world_view with view axes (right, forward, up)."""
    return Rotation.from_euler("ZXY", np.atleast_2d(ypr)).as_matrix()


# The stored RGB camera axes in view coordinates: x = down, y = left, z = forward.
_R_VIEW_RGB = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class Push:
    """An object moved by contact, not a grasp: between `t_start_s` and `t_end_s` it slides
    with the pinch point's horizontal motion (the hand pushing it), then stays."""

    object: str
    t_start_s: float
    t_end_s: float


@dataclass(frozen=True)
class JointDrive:
    """An articulated part the hand moves while it holds it (sim_eval/articulation.py):
    between `t_start_s` and `t_end_s` the joint follows the pinch point, a hinge by the pinch
    point's angle about its axis, a slide by its travel along it; then it stays."""

    joint: str
    t_start_s: float
    t_end_s: float


# The rate a drive's joint is sampled at before it is interpolated to the asked times: the
# hinge angle is unwrapped along the drive, so it must not depend on how densely it is asked.
DRIVE_SAMPLE_HZ = 240.0


@dataclass(frozen=True)
class Demonstration:
    """One episode's script; query it at any times in seconds from the start."""

    layout: SceneLayout
    duration_s: float
    phase_bounds: list[tuple[str, float, float]]  # (phase, start_s, end_s)
    sweep_kind: str  # "pan" or "walk"
    head_keys: list[HeadKey]
    hand_keys: list[HandKey]
    held_object: str  # the object the hand carries between attach and detach
    t_attach_s: float
    t_detach_s: float
    T_pinch_object: np.ndarray  # the held object in the pinch frame while held
    sway: np.ndarray  # (K, 4) head sway sinusoids: amplitude, freq Hz, phase, channel
    tremor: np.ndarray  # (K, 4) hand tremor sinusoids: amplitude, freq Hz, phase, axis
    # Until the first hand keyframe the resting hand moves with the body (walk-in, sweep).
    T_body_rest: np.ndarray
    mirror_hand: bool = False  # the left hand (the mirrored model, left shoulder)
    pushes: tuple[Push, ...] = ()  # objects the hand pushes, in time order
    drives: tuple[JointDrive, ...] = ()  # articulated parts the hand moves, in time order
    # A bimanual task's left hand: its own keys, tremor, held object and drives on this head
    # timeline (`mirror_hand` set); None in a single-arm task.
    left: Demonstration | None = None

    def num_frames(self, fps: float) -> int:
        """Frames a recording of it at `fps` holds: one at t = 0, then one every 1 / fps."""
        return int(np.floor(self.duration_s * fps)) + 1

    # --- head ------------------------------------------------------------------------------
    def T_world_rgb(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 4, 4) true RGB camera poses (stored-image axes)."""
        t = np.clip(np.asarray(t_s, dtype=np.float64), 0.0, self.duration_s)
        kt = np.array([k.t for k in self.head_keys])
        pos = PchipInterpolator(kt, np.stack([k.pos for k in self.head_keys]))(t)
        ypr = PchipInterpolator(kt, np.stack([k.ypr for k in self.head_keys]))(t)
        pos = pos + self._bob(t)
        for amp, freq, phase, ch in self.sway:
            wave = amp * np.sin(2 * np.pi * freq * t + phase)
            if ch < 3:
                pos[:, int(ch)] += wave
            else:
                ypr[:, int(ch) - 3] += wave
        R = _view_rotation(ypr) @ _R_VIEW_RGB
        return make_T(R, pos)

    def _bob(self, t: np.ndarray) -> np.ndarray:
        """Vertical head bob of the steps while walking in (and in a walk-in sweep)."""
        walking = np.zeros_like(t)
        for phase, a, b in self.phase_bounds:
            if phase == "walk_in" or (phase == "sweep" and self.sweep_kind == "walk"):
                env = np.clip(np.minimum(t - a, b - t) / 0.3, 0.0, 1.0)
                walking = np.maximum(walking, env * (1.0 if phase == "walk_in" else 0.3))
        bob = np.zeros((len(t), 3))
        bob[:, 2] = 0.012 * walking * np.sin(2 * np.pi * 1.8 * t)
        return bob

    def phase_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64)
        labels = np.full(len(t), self.phase_bounds[-1][0], dtype=object)
        for phase, a, b in reversed(self.phase_bounds):
            labels[(t >= a) & (t < b)] = phase
        return labels

    # --- hand ------------------------------------------------------------------------------
    def pinch_pose(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4, 4) T_world_pinch and (N,) opening of the hand, with tremor."""
        t = np.clip(np.asarray(t_s, dtype=np.float64), 0.0, self.duration_s)
        kt = np.array([k.t for k in self.hand_keys])
        seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
        raw = (t - kt[seg]) / np.maximum(kt[seg + 1] - kt[seg], 1e-9)
        s = _min_jerk(raw)
        linear = np.array([k.linear for k in self.hand_keys])[seg + 1]
        if linear.any():
            s = np.where(linear, np.clip(raw, 0.0, 1.0), s)
        P = np.stack([k.T_world_pinch[:3, 3] for k in self.hand_keys])
        pos = P[seg] + s[:, None] * (P[seg + 1] - P[seg])
        opening = np.array([k.opening for k in self.hand_keys])
        op = opening[seg] + s * (opening[seg + 1] - opening[seg])
        rots = Rotation.from_matrix(np.stack([k.T_world_pinch[:3, :3] for k in self.hand_keys]))
        R = np.empty((len(t), 3, 3))
        for j in np.unique(seg):
            idx = seg == j
            R[idx] = Slerp([0.0, 1.0], rots[[j, j + 1]])(s[idx]).as_matrix()
        T = make_T(R, pos)
        resting = t < kt[0]
        if resting.any():
            T[resting] = body_frame(self.T_world_rgb(t[resting])) @ self.T_body_rest
            op[resting] = self.hand_keys[0].opening
        for amp, freq, phase, axis in self.tremor:
            T[:, int(axis), 3] += amp * np.sin(2 * np.pi * freq * t + phase)
        return T, op

    def hand(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The hand's (N, 21, 3) world landmarks, (N, 3) elbow and (N, 3) shoulder positions."""
        T_pinch, opening = self.pinch_pose(t_s)
        lm = np.stack(
            [landmarks_world(T, o, self.mirror_hand) for T, o in zip(T_pinch, opening, strict=True)]
        )
        T_head = self.T_world_rgb(t_s)
        side = "left" if self.mirror_hand else "right"
        body = self.layout.body
        shoulder = shoulder_position(T_head, side, body)
        elbow = np.stack(
            [_elbow(s, w, side, body) for s, w in zip(shoulder, lm[:, 5], strict=True)]
        )
        return lm, elbow, shoulder

    def grasped(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64)
        return (t >= self.t_attach_s) & (t < self.t_detach_s)

    # --- objects ---------------------------------------------------------------------------
    def joint_positions(self, t_s: np.ndarray) -> dict[str, np.ndarray]:
        """(N,) position of each articulated joint of the layout: the driven ones follow the
        hand (`JointDrive`), the coupled ones their leader, the others stay at q0."""
        t = np.asarray(t_s, dtype=np.float64)
        driven: dict[str, np.ndarray] = {}
        hands = (self,) if self.left is None else (self, self.left)
        for hand, drive in ((h, d) for h in hands for d in h.drives):
            joint = self.layout.joint(drive.joint)
            n = max(2, int(np.ceil((drive.t_end_s - drive.t_start_s) * DRIVE_SAMPLE_HZ)) + 1)
            ts = np.linspace(drive.t_start_s, drive.t_end_s, n)
            pinch = hand.pinch_pose(ts)[0][:, :3, 3]
            if joint.kind == "hinge":
                moved = hinge_angle(joint, pinch)
            else:
                moved = (pinch - pinch[0]) @ np.asarray(joint.axis_world)
            before = driven.get(joint.name, np.full(len(t), joint.q0))
            driven[joint.name] = before + np.interp(t, ts, moved)
        return coupled_positions(self.layout.joints, driven, len(t))

    def object_poses(self, t_s: np.ndarray) -> dict[str, np.ndarray]:
        """(N, 4, 4) T_world_object per object: the held object rides in the pinch while held,
        a part on joints moves with them (several on one body compose in declaration order)."""
        t = np.asarray(t_s, dtype=np.float64)
        poses = {o.name: np.repeat(o.T[None], len(t), axis=0) for o in self.layout.objects}
        if self.layout.joints:
            q = self.joint_positions(t)
            for name in self.layout.articulated_objects:
                joints = [j for j in self.layout.joints if j.object == name]
                poses[name] = chain_motion(joints, q) @ self.layout.object(name).T
        if self.left is not None:
            self.left._carry(poses, t)
        if self.held_object in self.layout.articulated_objects:
            return poses  # held, it moves on its joint, not in the pinch
        self._carry(poses, t)
        for push in self.pushes:
            p0 = self.pinch_pose(np.array([push.t_start_s]))[0][0, :2, 3]
            p = self.pinch_pose(np.clip(t, push.t_start_s, push.t_end_s))[0][:, :2, 3]
            poses[push.object][:, :2, 3] += p - p0
        return poses

    def _carry(self, poses: dict[str, np.ndarray], t: np.ndarray) -> None:
        """Move the held object (unless a joint moves it) with the pinch while held."""
        if self.held_object in self.layout.articulated_objects:
            return
        held = self.grasped(t)
        T_pinch, _ = self.pinch_pose(np.where(held, t, self.t_attach_s))
        carried = T_pinch @ self.T_pinch_object
        final = self.pinch_pose(np.array([self.t_detach_s]))[0][0] @ self.T_pinch_object
        poses[self.held_object][held] = carried[held]
        poses[self.held_object][t >= self.t_detach_s] = final


MIRROR_X = np.array([-1.0, 1.0, 1.0])  # the left side of the body from the right's


def body_frame(T_world_rgb: np.ndarray) -> np.ndarray:
    """(N, 4, 4) the torso at the eye: x right, y forward, z up; follows the head's yaw only."""
    forward = T_world_rgb[:, :3, 2].copy()
    forward[:, 2] = 0.0
    forward /= np.maximum(np.linalg.norm(forward, axis=-1, keepdims=True), 1e-9)
    right = np.stack([forward[:, 1], -forward[:, 0], np.zeros(len(forward))], axis=-1)
    up = np.broadcast_to([0.0, 0.0, 1.0], right.shape)
    return make_T(np.stack([right, forward, up], axis=-1), T_world_rgb[:, :3, 3])


def shoulder_position(
    T_world_rgb: np.ndarray, side: str = "right", body: Body = Body()
) -> np.ndarray:
    """(N, 3) the shoulder of one side (the torso does not pitch with the head)."""
    right = np.array(body.shoulder_in_body_m)
    in_body = right if side == "right" else right * MIRROR_X
    return transform_points(body_frame(T_world_rgb), in_body)


def _elbow(
    shoulder: np.ndarray, wrist: np.ndarray, side: str = "right", body: Body = Body()
) -> np.ndarray:
    """Elbow of the body's upper arm and forearm, bending down and outwards. A wrist out of
    reach (a person leaning over the table) keeps the upper arm's length and stretches the
    forearm, which is drawn from this elbow to the wrist."""
    from sim_eval.human import _two_link_ik

    hint = np.array([0.5, -0.4, -0.8]) * (1.0 if side == "right" else MIRROR_X)
    joint, _ = _two_link_ik(shoulder, wrist, (body.upper_arm_m, body.forearm_m), hint=hint)
    return joint


def pinch_rotation(jaw_world: np.ndarray, fingers_world: np.ndarray) -> np.ndarray:
    """World pinch frame: x along the jaw (thumb -> index), y along the fingers."""
    return gram_schmidt(jaw_world, fingers_world)


@dataclass(frozen=True)
class HeadTimeline:
    """The head's keyframes up to manipulation: walk in, settle, sweep, settle (E.1, E.2)."""

    keys: list[HeadKey]
    bounds: list[tuple[str, float, float]]  # (phase, start_s, end_s)
    sweep_kind: str  # "pan" or "walk"
    t_manip_s: float  # manipulation starts: the head is still from here on
    manip_ypr: np.ndarray  # (3,) the head's orientation while manipulating


def walk_in_and_sweep(
    focus: np.ndarray, table_h: float, rng: np.random.Generator, tl: TimelineParams
) -> HeadTimeline:
    """Walk up to the table facing `focus` (3,), sweep the scene by a pan or a short walk-in
    (appendix E.1), and settle to manipulate."""
    eye = np.array(
        [
            focus[0] + rng.uniform(-0.05, 0.08),
            -uniform(rng, tl.stand_distance_m),
            table_h + uniform(rng, tl.eye_height_above_table_m),
        ]
    )
    to_mid = focus - eye
    look_yaw = -np.arctan2(to_mid[0], to_mid[1])
    look_pitch = -np.arctan2(-to_mid[2], np.linalg.norm(to_mid[:2]))
    start = eye + np.array([rng.uniform(-0.15, 0.15), -uniform(rng, tl.walk_in_distance_m), 0.0])
    t = 0.0
    keys = [HeadKey(t, start, np.array([rng.uniform(-0.1, 0.1), -0.3, 0.0]))]
    bounds: list[tuple[str, float, float]] = []
    walk_s = uniform(rng, tl.walk_in_s)
    sweep_kind = "walk" if rng.random() < tl.walk_sweep_probability else "pan"
    sweep_s = uniform(rng, tl.sweep_s)
    if sweep_kind == "pan":
        amp = np.deg2rad(uniform(rng, tl.sweep_pan_deg))
        keys.append(
            HeadKey(walk_s, eye.copy(), np.array([look_yaw + amp * 0.3, look_pitch * 0.8, 0.0]))
        )
        bounds.append(("walk_in", 0.0, walk_s))
        t = walk_s + uniform(rng, tl.settle_s)
        keys.append(HeadKey(t, eye.copy(), np.array([look_yaw + amp, look_pitch, 0.0])))
        bounds.append(("settle", walk_s, t))
        shift = np.array([uniform(rng, tl.sweep_pan_step_m), 0.0, 0.0])
        keys.append(HeadKey(t + sweep_s, eye + shift, np.array([look_yaw - amp, look_pitch, 0.0])))
    else:
        back = np.array([0.0, -uniform(rng, tl.sweep_walk_m), 0.0])
        keys.append(HeadKey(walk_s, eye + back, np.array([look_yaw, look_pitch * 0.9, 0.0])))
        bounds.append(("walk_in", 0.0, walk_s))
        t = walk_s + uniform(rng, tl.settle_s)
        keys.append(HeadKey(t, eye + back, np.array([look_yaw, look_pitch, 0.0])))
        bounds.append(("settle", walk_s, t))
        keys.append(HeadKey(t + sweep_s, eye.copy(), np.array([look_yaw, look_pitch, 0.0])))
    bounds.append(("sweep", t, t + sweep_s))
    t += sweep_s
    settle = uniform(rng, tl.settle_s)
    manip_ypr = np.array(
        [
            look_yaw + rng.uniform(-0.05, 0.05),
            look_pitch + rng.uniform(-0.05, 0.05),
            rng.uniform(-0.03, 0.03),
        ]
    )
    keys.append(HeadKey(t + settle, keys[-1].pos.copy(), manip_ypr))
    bounds.append(("settle", t, t + settle))
    return HeadTimeline(keys, bounds, sweep_kind, t + settle, manip_ypr)


class HandScript:
    """One hand's keyframes (the right's unless `side` says left), one motion primitive at a
    time: each step is a minimum-jerk segment from the last key (`Demonstration.pinch_pose`),
    its duration from a speed."""

    def __init__(
        self,
        head: HeadTimeline,
        table_h: float,
        rng: np.random.Generator,
        hp: HandParams,
        speed: float,
        side: str = "right",
    ) -> None:
        self.rng, self.hp, self.table_h, self.speed = rng, hp, table_h, speed
        T_head_manip = make_T(_view_rotation(head.manip_ypr)[0] @ _R_VIEW_RGB, head.keys[-1].pos)
        shoulder = shoulder_position(T_head_manip[None], side)[0]
        # The arm hangs by the side; the left hand's pose is the right's mirror image (its
        # pinch frame's x and y mirrored: the mirrored model's frame, sim_eval/human.py).
        mirror = np.ones(3) if side == "right" else MIRROR_X
        self.rest_pos = shoulder + np.array([0.04, 0.02, -0.6]) * mirror
        self.R_rest = pinch_rotation(np.array([0.0, 1.0, 0.0]), np.array([0.1, 0.0, -1.0]) * mirror)
        self.keys: list[HandKey] = []

    @property
    def t(self) -> float:
        """The time of the last key (s)."""
        return self.keys[-1].t

    def key(
        self, dt: float, pos: np.ndarray, R: np.ndarray, opening: float, linear: bool = False
    ) -> float:
        """A key `dt` after the last one (reached at constant speed if `linear`); its time."""
        tk = (self.keys[-1].t if self.keys else 0.0) + dt
        self.keys.append(HandKey(tk, make_T(R, pos), opening, linear))
        return tk

    def rest(self, t_s: float) -> float:
        """The relaxed hand by the side at time `t_s` (the first key: manipulation starts)."""
        return self.key(t_s, self.rest_pos, self.R_rest, self.hp.rest_opening)

    def pause(self, dt: float, opening: float | None = None) -> float:
        """Stay where the hand is for `dt`; the fingers close or open to `opening` meanwhile."""
        last = self.keys[-1]
        R, pos = last.T_world_pinch[:3, :3], last.T_world_pinch[:3, 3]
        return self.key(dt, pos, R, last.opening if opening is None else opening)

    def move(
        self, pos: np.ndarray, R: np.ndarray, opening: float, speed_mps: float, min_s: float
    ) -> float:
        """Move to a pose at `speed_mps` (taking at least `min_s`), scaled by the person's pace."""
        start = self.keys[-1].T_world_pinch[:3, 3]
        dt = max(min_s, float(np.linalg.norm(pos - start)) / speed_mps) / self.speed
        return self.key(dt, pos, R, opening)

    def via_in_front_of_table(self, toward: np.ndarray, height: float) -> np.ndarray:
        """A via point just in front of the table's edge: the hand rises before it reaches."""
        jitter = self.rng.normal(0.0, self.hp.approach_via_jitter_m, 3)
        x = 0.5 * (self.rest_pos[0] + toward[0]) + jitter[0]
        return np.array([x, -0.06 + 0.3 * jitter[1], self.table_h + height + abs(jitter[2])])


def rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class TopGrasp:
    """Where and how a hand grasps an object from above: across its width, fingers leaning
    forward, with the hover it descends from."""

    point: np.ndarray  # (3,) the pinch point
    R: np.ndarray  # (3, 3) the pinch frame at the grasp
    opening: float  # the hand's opening on the object
    pre: np.ndarray  # (3,) the hover above it
    R_pre: np.ndarray  # (3, 3) the hover's frame, off in yaw


def plan_top_grasp(obj: ObjectLayout, rng: np.random.Generator, hp: HandParams) -> TopGrasp:
    """A person's grasp from above of an object whose long axis is its x (appendix D.2)."""
    yaw = np.arctan2(obj.T[1, 0], obj.T[0, 0])  # the object's long axis yaw
    jaw = np.array([-np.sin(yaw), np.cos(yaw), 0.0])  # across the object, away from us
    jaw = rotz(np.deg2rad(rng.normal(0.0, hp.grasp_yaw_jitter_deg / 2))) @ jaw
    lean = np.deg2rad(uniform(rng, hp.finger_pitch_deg))
    fingers = (
        np.array([0.25, 0.0, 0.0])
        + np.sin(lean) * np.array([0, 1.0, 0])
        - np.array([0, 0, np.cos(lean)])
    )
    R = pinch_rotation(jaw, fingers)
    along = rng.uniform(-hp.grasp_along_axis_m, hp.grasp_along_axis_m)
    point = obj.T[:3, 3] + along * obj.T[:3, 0]
    opening = opening_for_tip_distance(obj.size_m[1] * uniform(rng, hp.squeeze))
    hover = rng.uniform(-hp.pre_grasp_offset_m, hp.pre_grasp_offset_m, 2)
    pre = point + np.array([*hover, uniform(rng, hp.approach_height_m)])
    yaw_error = np.deg2rad(rng.uniform(-hp.pre_grasp_yaw_deg, hp.pre_grasp_yaw_deg))
    return TopGrasp(point, R, opening, pre, rotz(yaw_error) @ R)


def turn_between(R_a: np.ndarray, R_b: np.ndarray, fraction: float) -> np.ndarray:
    """(3, 3) the rotation `fraction` of the way from R_a to R_b (SLERP)."""
    return Slerp([0, 1], Rotation.from_matrix([R_a, R_b]))(fraction).as_matrix()


@dataclass(frozen=True)
class SecondHand:
    """A bimanual task's left hand for `finish_demonstration`: its script (`side="left"`), the
    object it holds between attach and detach, and the joints it drives."""

    script: HandScript
    held: str
    t_attach_s: float
    t_detach_s: float
    drives: tuple[JointDrive, ...] = ()


def _tremor(rng: np.random.Generator, hp: HandParams) -> np.ndarray:
    """(6, 4) a hand's tremor and slow wander sinusoids: amplitude, freq Hz, phase, axis."""
    return np.array(
        [
            [hp.tremor_m * rng.uniform(0.5, 1.0), rng.uniform(7, 11), rng.uniform(0, 2 * np.pi), ax]
            for ax in range(3)
        ]
        + [
            [
                hp.wander_m * rng.uniform(0.5, 1.0),
                rng.uniform(0.3, 0.7),
                rng.uniform(0, 2 * np.pi),
                ax,
            ]
            for ax in range(3)
        ]
    )


def _attach_poses(demo: Demonstration, t_manip_s: float) -> None:
    """Fix the resting hand's place in the body frame at the start of manipulation (sway
    included), so that it does not jump when the keyframes take over, and the held object's
    pose in the pinch frame at the moment of attachment (tremor included)."""
    T_body = body_frame(demo.T_world_rgb(np.array([t_manip_s])))[0]
    object.__setattr__(demo, "T_body_rest", invert_T(T_body) @ demo.hand_keys[0].T_world_pinch)
    T_pinch_at_attach = demo.pinch_pose(np.array([demo.t_attach_s]))[0][0]
    T_object = demo.layout.object(demo.held_object).T
    object.__setattr__(demo, "T_pinch_object", invert_T(T_pinch_at_attach) @ T_object)


def finish_demonstration(
    layout: SceneLayout,
    head: HeadTimeline,
    hand: HandScript,
    held: str,
    t_attach_s: float,
    t_detach_s: float,
    tl: TimelineParams,
    pushes: tuple[Push, ...] = (),
    drives: tuple[JointDrive, ...] = (),
    left: SecondHand | None = None,
) -> Demonstration:
    """End the manipulation with the hand (both hands, with `left`) back at rest, hold still
    (E.2's FINISHED), and add the head's sway and the hands' tremor; `held` rides in the pinch
    between attach and detach (or on its joint, an articulated part), each of `pushes` slides
    with the hand and each of `drives` moves its joint with it."""
    rng, hp = hand.rng, hand.hp
    keys, bounds = head.keys, head.bounds
    t_done = hand.t if left is None else max(hand.t, left.script.t)
    bounds.append(("manipulation", head.t_manip_s, t_done))
    hold = uniform(rng, tl.hold_s)
    duration = t_done + hold
    if left is None:
        hand.pause(hold)
    else:  # the hand that finished first waits at rest for the other
        for script in (hand, left.script):
            script.pause(duration - script.t)
    bounds.append(("hold", t_done, duration + 1e-9))
    keys.append(HeadKey(duration, keys[-1].pos.copy(), head.manip_ypr.copy()))

    sway = np.array(
        [
            [
                tl.head_sway_m * rng.uniform(0.5, 1.0),
                rng.uniform(0.15, 0.4),
                rng.uniform(0, 2 * np.pi),
                ch,
            ]
            for ch in range(3)
        ]
        + [
            [
                np.deg2rad(tl.head_sway_deg) * rng.uniform(0.5, 1.0),
                rng.uniform(0.15, 0.35),
                rng.uniform(0, 2 * np.pi),
                ch,
            ]
            for ch in range(3, 6)
        ]
    )
    tremor = _tremor(rng, hp)
    left_demo = None
    if left is not None:  # drawn after the right hand's: a single-arm task's draws are as before
        left_demo = Demonstration(
            layout=layout,
            duration_s=duration,
            phase_bounds=bounds,
            sweep_kind=head.sweep_kind,
            head_keys=keys,
            hand_keys=left.script.keys,
            held_object=left.held,
            t_attach_s=left.t_attach_s,
            t_detach_s=left.t_detach_s,
            T_pinch_object=np.eye(4),
            sway=sway,
            tremor=_tremor(rng, hp),
            T_body_rest=np.eye(4),
            mirror_hand=True,
            drives=left.drives,
        )
        _attach_poses(left_demo, head.t_manip_s)
    demo = Demonstration(
        layout=layout,
        duration_s=duration,
        phase_bounds=bounds,
        sweep_kind=head.sweep_kind,
        head_keys=keys,
        hand_keys=hand.keys,
        held_object=held,
        t_attach_s=t_attach_s,
        t_detach_s=t_detach_s,
        T_pinch_object=np.eye(4),
        sway=sway,
        tremor=tremor,
        T_body_rest=np.eye(4),
        pushes=pushes,
        drives=drives,
        left=left_demo,
    )
    _attach_poses(demo, head.t_manip_s)
    return demo
