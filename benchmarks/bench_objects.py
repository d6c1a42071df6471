"""Objects stage cost per object per sweep, piece by piece, and its accuracy.

On the rendered 30-frame sweep of tests/fixtures/objects.py at the decode resolution (240x320),
each piece of `localize_objects` is timed (best of a few repeats) beside the in-process
baseline: JPEG-decoding the same sweep frames, which the stage must do anyway. With
`--synthetic N` it also decodes N default synthetic Serve Bread recordings and prints each
object's position and long-axis error against their ground truth (issue 4 acceptance).
Run: `.venv/bin/python -m benchmarks.bench_objects [--synthetic 3]`.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from schemas.task_specs import SERVE_BREAD
from sim_eval.synth import SynthParams, generate_uploads
from tasks.decode import decode_jpeg, encode_jpeg
from tasks.objects import (
    ObjectParams,
    _detect_and_segment,
    assess_tracks,
    contour_keypoints,
    contour_tangents,
    localize_objects,
    refine_points,
    triangulate_dlt,
)
from tasks.perception import build_backends
from tests.fixtures.objects import localize_synthetic, long_axis_error_deg, render_sweep_scene

REPEATS = 3


def _best_ms(fn: Callable[[], object]) -> float:
    best = np.inf
    for _ in range(REPEATS):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return 1e3 * best


def bench_pieces() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        scene = render_sweep_scene(Path(tmp))
    params = ObjectParams()
    backends = build_backends(params.perception)
    images, K, poses = scene.images, scene.K, scene.T_world_cam
    first = images[0]
    specs = SERVE_BREAD.objects
    jpegs = [encode_jpeg(image, 92) for image in images]

    masks = [_detect_and_segment(first, spec, backends) for spec in specs]
    keypoints = np.vstack([contour_keypoints(m, params.num_keypoints) for m in masks])
    tracks, visible = backends.tracker.track(images, keypoints)
    offsets = np.cumsum([0] + [params.num_keypoints] * len(specs))
    tangents = np.concatenate(
        [contour_tangents(tracks[:, a:b]) for a, b in itertools.pairwise(offsets)], axis=1
    )
    dlt = triangulate_dlt(tracks, visible, K, poses)
    huber = params.model_copy(update={"refinement": "huber"})
    colmap = params.model_copy(update={"refinement": "pycolmap"})
    refined = refine_points(tracks, visible, tangents, K, poses, dlt, first.shape[:2], huber)

    n = len(specs)
    pieces = {
        "jpeg decode of the sweep (baseline)": (
            _best_ms(lambda: [decode_jpeg(j) for j in jpegs]),
            1,
        ),
        "detect (colour)": (
            _best_ms(
                lambda: [backends.detector.detect(first, s.prompt, s.appearance) for s in specs]
            ),
            n,
        ),
        "detect + segment (GrabCut)": (
            _best_ms(lambda: [_detect_and_segment(first, s, backends) for s in specs]),
            n,
        ),
        "contour keypoints": (
            _best_ms(lambda: [contour_keypoints(m, params.num_keypoints) for m in masks]),
            n,
        ),
        "track (LK, all objects at once)": (
            _best_ms(lambda: backends.tracker.track(images, keypoints)),
            n,
        ),
        "triangulate (DLT)": (_best_ms(lambda: triangulate_dlt(tracks, visible, K, poses)), n),
        "refine (Huber, contour-aware)": (
            _best_ms(
                lambda: refine_points(
                    tracks, visible, tangents, K, poses, dlt, first.shape[:2], huber
                )
            ),
            n,
        ),
        "refine (pycolmap RANSAC)": (
            _best_ms(
                lambda: refine_points(
                    tracks, visible, tangents, K, poses, dlt, first.shape[:2], colmap
                )
            ),
            n,
        ),
        "assess tracks": (
            _best_ms(lambda: assess_tracks(tracks, visible, tangents, K, poses, refined, huber)),
            n,
        ),
        "localize_objects (whole stage, Huber)": (
            _best_ms(lambda: localize_objects(images, K, poses, SERVE_BREAD, huber)),
            n,
        ),
    }
    baseline_ms = pieces["jpeg decode of the sweep (baseline)"][0]
    print(f"sweep: {len(images)} frames {first.shape[1]}x{first.shape[0]}, {n} objects")
    print(f"{'piece':42s} {'ms/sweep':>9s} {'ms/object':>10s} {'x jpeg':>7s}")
    for name, (ms, per) in pieces.items():
        print(f"{name:42s} {ms:9.1f} {ms / per:10.1f} {ms / baseline_ms:7.2f}")

    for refinement in ("huber", "pycolmap"):
        estimates = localize_objects(
            images, K, poses, SERVE_BREAD, params.model_copy(update={"refinement": refinement})
        )
        for e in estimates:
            error_cm = 100 * np.linalg.norm(
                e.T_world_obj[:3, 3] - scene.true_position_world[e.name]
            )
            line = f"rendered sweep, {refinement:8s} {e.name:9s} position {error_cm:5.2f} cm"
            if e.name in scene.true_long_axis_world:
                axis = long_axis_error_deg(e.T_world_obj, scene.true_long_axis_world[e.name])
                line += f", long axis {axis:4.1f} deg"
            print(line)


def bench_synthetic(episodes: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        uploads = generate_uploads(
            "serve_bread", episodes, 0, Path(tmp) / "inbox", workers=2, params=SynthParams()
        )
        positions, axes = [], []
        for upload in uploads:
            folder = Path(tmp) / f"decoded_{upload.name}"
            folder.mkdir()
            errors = localize_synthetic(upload, folder)
            for name, (position_m, axis_deg) in errors.items():
                positions.append(position_m)
                line = f"{upload.name} {name:9s} position {100 * position_m:5.2f} cm"
                if axis_deg is not None:
                    axes.append(axis_deg)
                    line += f", long axis {axis_deg:4.1f} deg"
                print(line)
    print(
        f"synthetic, {episodes} recordings: position median {100 * np.median(positions):.2f} cm "
        f"(bound 2 cm), croissant long axis median {np.median(axes):.1f} deg (bound 15 deg)"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--synthetic", type=int, default=0, help="synthetic recordings to score")
    args = parser.parse_args(argv)
    bench_pieces()
    if args.synthetic:
        bench_synthetic(args.synthetic)


if __name__ == "__main__":
    main()
