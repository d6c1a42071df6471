"""Synthetic episode generation speed against real time (issue 3: must beat real time on 2 cores).

Generates one ~20 s serve_bread episode at the default resolution (704x704 fisheye from a
512x512 pinhole render, H.264) and prints its wall time over the video's duration, plus the
per-frame costs of the parts in the same process: render + fisheye warp, and encoding.
Run: `.venv/bin/python -m benchmarks.bench_synth`.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _seed_near(duration_s: float) -> tuple[int, float]:
    """The seed (of the first 50) whose scripted episode is closest to `duration_s`."""
    from sim_eval.tasks import get_task

    serve = get_task("serve_bread")

    best = (0, float("inf"))
    for seed in range(50):
        rng = np.random.default_rng(seed)
        demo = serve.script(serve.sample_layout(rng), rng)
        if abs(demo.duration_s - duration_s) < abs(best[1] - duration_s):
            best = (seed, demo.duration_s)
    return best


def _part_costs(upload: Path, frames: int = 60) -> tuple[float, float]:
    """Mean ms per frame of render+warp and of encoding, measured on the generated episode."""
    import av

    from sim_eval.ground_truth import read_ground_truth
    from sim_eval.head_camera import HeadCameraRenderer
    from sim_eval.synth import SynthParams
    from sim_eval.tasks import get_task

    p = SynthParams()
    gt = read_ground_truth(upload)
    calibration_json = (upload / "device_calibration.json").read_text()
    renderer = HeadCameraRenderer(
        get_task(gt.layout.task), gt.layout, calibration_json, p.width, p.render_size, p.fovy_deg
    )
    T = gt.array("T_world_rgb")
    hand = [gt.array(f"right_{c}_world") for c in ("landmarks", "elbow", "shoulder")]
    objects = {o.name: gt.array(f"{o.name}_T_world") for o in gt.layout.objects}
    ks = np.linspace(0, len(T) - 1, frames).astype(int)
    images = []
    start = time.perf_counter()
    for k in ks:
        renderer.set_state(
            T[k], {"right": tuple(a[k] for a in hand)}, {n: v[k] for n, v in objects.items()}
        )
        images.append(renderer.render_rgb())
    render_ms = (time.perf_counter() - start) / frames * 1e3
    renderer.close()
    with tempfile.TemporaryDirectory() as tmp, av.open(f"{tmp}/x.mp4", "w") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width = stream.height = p.width
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(p.crf), "preset": p.preset}
        start = time.perf_counter()
        for image in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
        encode_ms = (time.perf_counter() - start) / frames * 1e3
    return render_ms, encode_ms


def main() -> None:
    from sim_eval.synth import generate_episode

    seed, duration_s = _seed_near(20.0)
    with tempfile.TemporaryDirectory() as tmp:
        start, cpu_start = time.perf_counter(), time.process_time()
        upload = generate_episode("serve_bread", seed, Path(tmp) / "episode")
        wall_s = time.perf_counter() - start
        cpu_s = time.process_time() - cpu_start  # all threads of this process
        render_ms, encode_ms = _part_costs(upload)
    frame_ms = 1e3 / 30
    print(f"episode: seed {seed}, {duration_s:.1f} s of 30 fps video at 704x704")
    print(f"generation: {wall_s:.1f} s wall = {wall_s / duration_s:.2f} x real time "
          f"({duration_s / wall_s:.2f}x faster than real time)")  # fmt: skip
    # On a busy shared machine the wall time mostly measures the other processes; the CPU
    # time says what two idle cores would need: at most cpu_s, at least cpu_s / 2.
    print(f"cpu time: {cpu_s:.1f} s = {cpu_s / duration_s:.2f} core-seconds per video second "
          f"(wall on 2 idle cores: {cpu_s / 2:.1f} to {cpu_s:.1f} s)")  # fmt: skip
    print(f"per frame: render+warp {render_ms:.1f} ms, encode {encode_ms:.1f} ms, "
          f"real-time budget {frame_ms:.1f} ms (render and encode run in two threads)")  # fmt: skip
    print(f"cpu count: {os.cpu_count()}, load average: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
