"""Appearance presets of the synthetic generator (issue 33 items 1 and 3): nominal unchanged, the
other presets' tables, clutter, lights, sensor and body drawn as specified, seeded, recorded."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from schemas.errors import HumanEgoError
from schemas.overrides import apply_overrides
from schemas.task_specs import SERVE_BREAD
from sim_eval.appearance import (
    APPEARANCES,
    BODY_SCALE,
    PRESETS,
    SHOULDER_SHIFT_M,
    TableLook,
    draw_appearance,
    inside_hint,
    light_tint,
)
from sim_eval.demonstration import DemoParams, HandParams, TimelineParams
from sim_eval.fisheye import DEFAULT_CALIBRATION_JSON
from sim_eval.ground_truth import read_ground_truth
from sim_eval.head_camera import HeadCameraRenderer
from sim_eval.human import ARM_SEGMENTS, SKELETON_BONES, Body
from sim_eval.preview import appearance_label
from sim_eval.scenes import TABLE_SIZE_XY, _material_texture
from sim_eval.sensor import (
    CameraEffects,
    SensorEffects,
    blur_kernel,
    exposure_gains,
    vignetting_mask,
)
from sim_eval.synth import SynthParams, generate_uploads
from sim_eval.tasks import get_task
from tests.fixtures.recordings import ARIA_TESTDATA

SERVE = get_task("serve_bread")
SERVE_CALIBRATION = DEFAULT_CALIBRATION_JSON.read_text()

# A short episode at a small render size: every file still written as `humanego synth` does.
SHORT = SynthParams(
    render_size=128,
    demo=DemoParams(
        timeline=TimelineParams(walk_in_s=(1.0, 1.0), hold_s=(1.1, 1.1)),
        hand=HandParams(speed_scale=(2.5, 2.5), transport_speed_mps=(0.2, 0.2)),
    ),
)
# sha256 of every file of `generate_uploads("serve_bread", 1, 3, ..., params=SHORT)`, written by
# the generator at b218e8d, before appearance presets existed, with requirements.lock's
# libraries and Debian's Mesa llvmpipe. Another Mesa, libx264 or pyarrow can change rgb.mp4 or
# frames.parquet by itself: then regenerate these at b218e8d on that machine.
NOMINAL_BEFORE_PRESETS = {
    "device_calibration.json": "a596bd711ed6636425eade10df615de92da4660be828cc96a7c5c01eec9c72a2",
    "ground_truth/frames.parquet": (
        "76b748c9b69ded9eba1337ea269888526bd7a2829709f7ba110cea8ea00c3458"
    ),
    "ground_truth/scene.json": "36573fd899ce0a1de58d9b611581e175b5edc5249232e002bcb598b6572621c9",
    "mps/hand_tracking/hand_tracking_results.csv": (
        "6111ee14fd60b8c1e997a9947c68798780b0e4d447aa33bb2bd6a2bbd7b0dd94"
    ),
    "mps/hand_tracking/summary.json": (
        "2ffd28b0c1a03f74c7892636477a0d76dd97b7d46c2a267e94df7b97e43eaf9d"
    ),
    "mps/slam/closed_loop_trajectory.csv": (
        "e45bca55461e103b73be0889512f78216d05eaf6e96fffbc7e52a2a84937df47"
    ),
    "mps/slam/summary.json": "6079a92b1ba2e59a0c733fbbb1396c98aeb2fd4a52756d2c01435063db048c21",
    "recording.json": "1c15a8b8481efdba1fdd43071f249ac122e0ac24e6d68ef3335dc9365cf0cdbc",
    "rgb.mp4": "13a3ac3df06db334986a9c102b0b329ae9a6e1fd36362cfdf0a224767f7dcb7a",
    "rgb_timestamps.csv": "cd8a4ecb6134ff9ad1271dff1fa678ee635aa300ed1be30176f499a18a16f91a",
}


def _digests(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _draws(preset: str, count: int) -> list:
    """`count` appearances of a preset over Serve Bread layouts, seeded 0..count-1."""
    out = []
    for seed in range(count):
        layout = SERVE.sample_layout(np.random.default_rng(seed))
        out.append(
            (layout, draw_appearance(preset, layout, SERVE.spec, np.random.default_rng(seed)))
        )
    return out


@pytest.fixture(scope="module")
def preset_uploads(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One short Serve Bread upload per non-nominal preset, seed 3."""
    inbox = tmp_path_factory.mktemp("appearance_inbox")
    return {
        preset: generate_uploads(
            "serve_bread", 1, 3, inbox / preset, workers=1,
            params=SHORT.model_copy(update={"appearance": preset}),
        )[0]
        for preset in ("cluttered", "dim")
    }  # fmt: skip


def test_nominal_recording_is_byte_identical_to_the_generator_before_presets(
    tmp_path: Path,
) -> None:
    (upload,) = generate_uploads("serve_bread", 1, 3, tmp_path, workers=1, params=SHORT)
    assert _digests(upload) == NOMINAL_BEFORE_PRESETS
    assert read_ground_truth(upload).appearance_preset == "nominal"


def test_synth_set_chooses_a_preset_and_refuses_an_unknown_one() -> None:
    assert apply_overrides(SynthParams(), ["appearance=dim"]).appearance == "dim"
    assert SynthParams().appearance == "nominal"
    with pytest.raises(HumanEgoError) as error:
        apply_overrides(SynthParams(), ["appearance=wood"])
    assert "--set appearance=wood" in str(error.value)
    assert all(name in str(error.value) for name in APPEARANCES)


def test_ground_truth_records_the_drawn_appearance(preset_uploads: dict[str, Path]) -> None:
    """The recorded draw is the preset's draw from the episode seed's own stream; the same seed
    gives it again, another seed another one."""
    from sim_eval.synth import _episode_seed

    for preset, upload in preset_uploads.items():
        gt = read_ground_truth(upload)
        assert gt.appearance_preset == preset
        seed = _episode_seed(3, 0)
        layout = SERVE.sample_layout(np.random.default_rng(seed))
        stream = np.random.SeedSequence([seed, 2, APPEARANCES.index(preset)])
        again = draw_appearance(preset, layout, SERVE.spec, np.random.default_rng(stream))
        assert gt.layout.appearance == again
        other = draw_appearance(
            preset, layout, SERVE.spec, np.random.default_rng(stream.spawn(1)[0])
        )
        assert other != again
        assert appearance_label(gt).startswith(f"appearance: {preset}: ")


def test_presets_keep_the_layout_and_the_script(preset_uploads: dict[str, Path]) -> None:
    """An appearance draws from its own stream: the objects and the hand are nominal's."""
    cluttered = read_ground_truth(preset_uploads["cluttered"])
    dim = read_ground_truth(preset_uploads["dim"])
    assert cluttered.layout.objects == dim.layout.objects
    np.testing.assert_array_equal(
        cluttered.array("right_landmarks_world"), dim.array("right_landmarks_world")
    )


def test_same_seed_gives_identical_preset_files(
    preset_uploads: dict[str, Path], tmp_path: Path
) -> None:
    params = SHORT.model_copy(update={"appearance": "dim"})
    (again,) = generate_uploads("serve_bread", 1, 3, tmp_path, workers=1, params=params)
    assert _digests(again) == _digests(preset_uploads["dim"])


# --- tables ----------------------------------------------------------------------------------


def _value(material: str, seed: int = 1) -> np.ndarray:
    rgb = np.frombuffer(
        _material_texture(TableLook(material=material, hsv=(15, 150, 150), seed=seed)), np.uint8
    ).reshape(512, 512, 3)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[..., 2].astype(np.float64)


def test_table_materials_have_their_own_texture_statistics() -> None:
    """Wood: grain and rings along the table's x (the value changes across y); stone:
    isotropic mottling; cloth: a periodic weave; laminate: next to no texture."""
    grad = {}
    for material in ("wood", "stone", "cloth", "laminate"):
        v = _value(material)
        grad[material] = (np.abs(np.diff(v, axis=0)).mean(), np.abs(np.diff(v, axis=1)).mean())
    assert grad["wood"][0] > 2.5 * grad["wood"][1]
    assert 0.7 < grad["stone"][0] / grad["stone"][1] < 1.4
    assert _value("laminate").std() < 4.0 < _value("stone").std()
    spectrum = np.abs(np.fft.rfft(_value("cloth").mean(axis=0) - _value("cloth").mean()))
    threads = round(512 / 6.0)  # the weave's 6-texel period along x
    assert spectrum.argmax() in (threads - 1, threads, threads + 1)


def test_kitchen_tables_take_the_objects_hues() -> None:
    draws = _draws("kitchen", 120)
    near = [look.table for _, look in draws if look.table.near_hint_of is not None]
    assert {look.table.material for _, look in draws} == {"wood", "stone", "laminate"}
    assert 0.35 < len(near) / len(draws) < 0.65
    assert {t.near_hint_of for t in near} == {o.name for o in SERVE_BREAD.objects}
    for table in near:
        hint = SERVE_BREAD.object(table.near_hint_of).appearance
        assert inside_hint(table.hsv, hint)
        # Much of the texture itself reads as the object to the colour detector.
        rgb = np.frombuffer(_material_texture(table), np.uint8).reshape(512, 512, 3)
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        inside = cv2.inRange(hsv, np.array(hint.hsv_low), np.array(hint.hsv_high)) > 0
        assert inside.mean() > 0.4, table
    # Wooden tables are in the croissant's hues even when not drawn near its hint.
    croissant = SERVE_BREAD.object("croissant").appearance
    wood = [t for _, look in draws if (t := look.table).material == "wood" and not t.near_hint_of]
    assert np.mean([croissant.hsv_low[0] <= t.hsv[0] <= croissant.hsv_high[0] for t in wood]) > 0.8


# --- clutter ---------------------------------------------------------------------------------


def test_lookalikes_imitate_their_object_and_stand_clear_of_the_task() -> None:
    hints = [o.appearance for o in SERVE_BREAD.objects]
    kinds = set()
    for layout, look in _draws("cluttered", 40):
        assert len(look.clutter) >= 4
        alike = [item for item in look.clutter if item.lookalike is not None]
        assert len(alike) >= 2
        for item in alike:
            obj = layout.object(item.lookalike_of)
            kinds.add((item.lookalike_of, item.lookalike))
            if item.lookalike == "colour":  # its colour, another shape
                assert inside_hint(item.hsv, SERVE_BREAD.object(obj.name).appearance)
                assert item.shape != ("cylinder" if obj.name == "plate" else "ellipsoid")
            else:  # its shape and size, another colour
                assert not any(inside_hint(item.hsv, h) for h in hints)
                np.testing.assert_allclose(item.size_m, obj.size_m, rtol=0.11)
        (cx, cy), (sx, sy) = layout.table_center_xy, TABLE_SIZE_XY
        for item in look.clutter:
            x, y = item.xy
            assert abs(x - cx) < sx / 2 and abs(y - cy) < sy / 2
            for obj in layout.objects:
                gap = np.linalg.norm(np.subtract(item.xy, obj.T[:2, 3]))
                assert gap > 0.5 * (np.hypot(*obj.size_m[:2]) + np.hypot(*item.size_m[:2]))
    assert kinds == {(o, k) for o in ("croissant", "plate") for k in ("colour", "shape")}


def test_a_colour_lookalike_renders_inside_its_objects_hint() -> None:
    """Seen from above under a cluttered preset's light, a colour look-alike of each object
    reads as that object to its HSV hint."""
    found = {}
    for layout, look in _draws("cluttered", 20):
        for item in look.clutter:
            if item.lookalike == "colour":
                found.setdefault(
                    item.lookalike_of, (layout.model_copy(update={"appearance": look}), item)
                )
    assert set(found) == {"croissant", "plate"}
    for name, (layout, item) in found.items():
        hint = SERVE_BREAD.object(name).appearance
        renderer = HeadCameraRenderer(SERVE, layout, SERVE_CALIBRATION, 704, 256, 124.0)
        try:
            T = np.eye(4)  # 25 cm above the item, looking straight down: it fills the centre
            T[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
            T[:3, 3] = [*item.xy, layout.table_height_m + item.size_m[2] + 0.25]
            renderer.set_state(T, {}, {}, {})
            hsv = cv2.cvtColor(renderer.render_rgb(human=False), cv2.COLOR_RGB2HSV)
        finally:
            renderer.close()
        centre = hsv[340:364, 340:364]
        inside = cv2.inRange(centre, np.array(hint.hsv_low), np.array(hint.hsv_high)) > 0
        assert inside.mean() > 0.8, (name, item)


# --- light and sensor ------------------------------------------------------------------------


def test_dim_light_is_darker_warmer_and_slower_than_the_kitchens() -> None:
    dim = [look for _, look in _draws("dim", 30)]
    kitchen = [look for _, look in _draws("kitchen", 30)]
    assert max(d.lighting.intensity for d in dim) < min(k.lighting.intensity for k in kitchen)
    assert max(d.camera.exposure_ms for d in dim) > 2 * max(k.camera.exposure_ms for k in kitchen)
    assert np.mean([d.camera.read_noise for d in dim]) > 2 * np.mean(
        [k.camera.read_noise for k in kitchen]
    )
    warm, daylight = light_tint(2700.0), light_tint(6500.0)
    assert warm[0] > warm[1] > warm[2]
    np.testing.assert_allclose(daylight, 1.0)


def test_random_spans_every_named_preset() -> None:
    wide = PRESETS["random"]
    for name in ("kitchen", "cluttered", "dim"):
        for field, value in PRESETS[name]:
            if isinstance(value, tuple) and len(value) == 2 and field != "materials":
                lo, hi = getattr(wide, field)
                assert lo <= value[0] and value[1] <= hi, (name, field)


def test_the_vignetting_mask_is_arias_own() -> None:
    real = cv2.imread(
        str(ARIA_TESTDATA / "vignetting_mask" / "rgb_vignetting_half_reso_mask.png"),
        cv2.IMREAD_UNCHANGED,
    )
    np.testing.assert_array_equal(vignetting_mask(1408), real[..., 0].astype(np.float32) / 255.0)


def _effects(**change: float) -> CameraEffects:
    values = dict(exposure_gain=1.0, exposure_wobble=0.0, exposure_ms=0.0, read_noise=0.0,
                  shot_noise=0.0, vignetting=0.0, seed=5)  # fmt: skip
    return CameraEffects(**{**values, **change})


def _apply(effects: CameraEffects, image: np.ndarray, motion=(0.0, 0.0)) -> np.ndarray:
    """One frame through the sensor, at t = 0 with an image motion (u, v) in pixels."""
    gains = exposure_gains(effects, np.array([0.0]))
    return SensorEffects(effects, gains, np.array([motion]), image.shape[0])(0, image)


def test_sensor_darkens_the_rim_as_the_mask_does() -> None:
    grey = np.full((704, 704, 3), 180, np.uint8)
    assert np.array_equal(_apply(_effects(), grey), grey)  # no effect: unchanged
    out = _apply(_effects(vignetting=1.0), grey).astype(float)[..., 0]
    mask = vignetting_mask(704)
    centre, rim = out[352, 352], out[352, 40]
    linear_ratio = (rim / centre) ** 2.2
    assert abs(linear_ratio - mask[352, 40] / mask[352, 352]) < 0.03
    assert out[5, 5] == 0  # outside the image circle


def test_motion_blur_follows_the_head_motion() -> None:
    image = np.zeros((704, 704, 3), np.uint8)
    image[:, 350:354] = 255  # a vertical bar
    across = _apply(_effects(), image, motion=(12.0, 0.0))[..., 0]
    along = _apply(_effects(), image, motion=(0.0, 12.0))[..., 0]
    assert (across[352] > 0).sum() > 12  # smeared sideways
    assert (along[352] > 0).sum() == 4  # moving along itself: unchanged
    kernel = blur_kernel(np.array([3.0, 4.0]))
    assert abs(kernel.sum() - 1.0) < 1e-6 and blur_kernel(np.array([0.2, 0.1])) is None


def test_sensor_noise_grows_with_the_signal_and_is_seeded() -> None:
    effects = _effects(read_noise=0.004, shot_noise=0.004)
    dark, bright = (np.full((704, 704, 3), v, np.uint8) for v in (40, 200))
    linear_std = [
        ((_apply(effects, im).astype(float) / 255) ** 2.2)[200:500, 200:500].std()
        for im in (dark, bright)
    ]
    assert linear_std[1] > 3 * linear_std[0]
    assert np.array_equal(_apply(effects, bright), _apply(effects, bright))


def test_exposure_wanders_about_its_gain() -> None:
    gains = exposure_gains(
        _effects(exposure_gain=1.5, exposure_wobble=0.1), np.linspace(0, 20, 600)
    )
    assert 1.5 * np.exp(-0.1) - 1e-9 <= gains.min() < gains.max() <= 1.5 * np.exp(0.1) + 1e-9
    assert gains.max() / gains.min() > 1.05


# --- body ------------------------------------------------------------------------------------


def test_bodies_vary_within_their_bounds() -> None:
    nominal = Body()
    bodies = [look.body for _, look in _draws("random", 60)]
    for body in bodies:
        assert abs(body.upper_arm_m / nominal.upper_arm_m - 1) <= BODY_SCALE
        assert abs(body.forearm_m / nominal.forearm_m - 1) <= BODY_SCALE
        shift = np.subtract(body.shoulder_in_body_m, nominal.shoulder_in_body_m)
        assert np.abs(shift).max() <= SHOULDER_SHIFT_M
    lengths = [b.upper_arm_m for b in bodies]
    assert max(lengths) / min(lengths) > 1.15
    assert len({b.sleeve.length for b in bodies if b.sleeve}) == 3
    assert any(b.sleeve is None for b in bodies)


def test_the_drawn_body_is_the_rendered_one(preset_uploads: dict[str, Path]) -> None:
    """Ground truth's shoulder and elbow follow the body; the renderer dresses it."""
    from sim_eval.demonstration import body_frame

    gt = read_ground_truth(preset_uploads["dim"])
    body = gt.layout.appearance.body
    shoulder, elbow = gt.array("right_shoulder_world"), gt.array("right_elbow_world")
    upper = np.linalg.norm(elbow - shoulder, axis=1)
    np.testing.assert_allclose(upper, body.upper_arm_m, atol=1e-6)
    T_body = body_frame(gt.array("T_world_rgb"))
    in_body = np.einsum("nji,nj->ni", T_body[:, :3, :3], shoulder - T_body[:, :3, 3])
    np.testing.assert_allclose(in_body, np.broadcast_to(body.shoulder_in_body_m, in_body.shape),
                               atol=1e-9)  # fmt: skip
    renderer = HeadCameraRenderer(SERVE, gt.layout, SERVE_CALIBRATION, 704, 64, 124.0)
    try:
        model = renderer.model
        palm = model.geom("hand_right_geom_palm").rgba[:3]
        np.testing.assert_allclose(palm, body.skin_rgb, atol=1e-6)
        upper_arm = model.geom(f"hand_right_geom_{len(SKELETON_BONES) + ARM_SEGMENTS - 1}")
        expected = body.sleeve.rgb if body.sleeve else body.skin_rgb
        np.testing.assert_allclose(upper_arm.rgba[:3], expected, atol=1e-6)
    finally:
        renderer.close()
