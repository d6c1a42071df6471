"""Preprocessing cost per minute of recording, against bare frame decoding of the same recording
and against a real Aria frame's decode.

Times each stage's task body (load inputs, compute, write the artefact) on one recording, the
bare decode of its frames (`Recording.iter_frames`, nothing else) as the baseline (DESIGN.md 8),
then the whole flow through Prefect twice in a fresh data dir: cold, and unchanged (all cache
hits). Default input: one synthetic Serve Bread episode of about 60 s (the scripted
demonstration with a 40 s final hold), generated first.

The synthetic recording is a 704x704 H.264 file that decodes in well under a millisecond a frame;
a real Aria Gen1 recording decodes 1408x1408 JPEG frames from VRS. The real floor is measured in
the same run on `../shared/testdata`'s sample VRS (issue 33), and every stage's cost per frame
is printed against it as well: what preprocessing adds beyond decoding, per real frame.
Run: `.venv/bin/python -m benchmarks.bench_preprocess [RECORDING_PATH]`.
"""

from __future__ import annotations

import hashlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")


SAMPLE_VRS = Path("../shared/testdata/aria/gen1/aria_everyday_activities_test_data/recording.vrs")


def real_frame_decode_cpu_s(vrs: Path = SAMPLE_VRS, passes: int = 5) -> float:
    """Median CPU seconds to read and decode one RGB frame of a real Aria VRS (stream 214-1,
    the reader `tasks/recordings/aria.py` uses), over `passes` passes of its frames."""
    from projectaria_tools.core import data_provider
    from projectaria_tools.core.stream_id import StreamId

    from tasks.recordings.aria import RGB_STREAM_ID

    provider = data_provider.create_vrs_data_provider(str(vrs))
    stream = StreamId(RGB_STREAM_ID)
    count = provider.get_num_data(stream)
    per_frame = []
    for _ in range(passes):
        start = time.process_time()
        for index in range(count):
            provider.get_image_data_by_index(stream, index)[0].to_numpy_array()
        per_frame.append((time.process_time() - start) / count)
    return statistics.median(per_frame)


def _timed(fn, *args):
    """(result, wall seconds, CPU seconds of this process): a busy machine inflates wall time
    far more than CPU time, so the per-frame columns compare CPU with CPU."""
    start, cpu = time.perf_counter(), time.process_time()
    result = fn(*args)
    return result, time.perf_counter() - start, time.process_time() - cpu


def main(argv: list[str] | None = None) -> None:
    from prefect import flow

    from flows.preprocess import preprocess
    from flows.service.local_server import use_server
    from schemas.task_specs import get_task_spec
    from storage.settings import get_settings
    from tasks import pipeline
    from tasks.pipeline import PreprocessParams
    from tasks.recordings import open_recording
    from tests.fixtures.registry import register_frames_recording

    argv = sys.argv[1:] if argv is None else argv
    work = Path(tempfile.mkdtemp(prefix="bench_preprocess_"))
    if argv:
        path = Path(argv[0])
    else:
        from sim_eval.synth import SynthParams, generate_episode

        synth = SynthParams()
        timeline = synth.demo.timeline.model_copy(update={"hold_s": (40.0, 41.0)})
        demo = synth.demo.model_copy(update={"timeline": timeline})
        path = generate_episode(
            "serve_bread", 1, work / "upload", synth.model_copy(update={"demo": demo})
        )
    recording = open_recording(path)
    minutes = recording.metadata.duration_s / 60.0
    print(
        f"recording: {recording.metadata.num_frames} frames, {recording.metadata.duration_s:.1f} s,"
        f" {recording.metadata.width}x{recording.metadata.height} ({recording.metadata.kind})"
    )

    _, bare_s, bare_cpu = _timed(lambda: sum(1 for _ in recording.iter_frames()))
    print(f"{'bare frame decode':<28}{bare_s:8.2f} s {bare_s / minutes:8.1f} s/min   1.00x")

    os.environ["HUMANEGO_DATA_DIR"] = str(work / "direct")
    params = PreprocessParams()
    spec = get_task_spec("serve_bread")
    rid = hashlib.sha256(str(path).encode()).hexdigest()
    wall, cpu = {}, {}

    def stage(name: str, fn, *args):
        result, wall[name], cpu[name] = _timed(fn, *args)
        return result

    d = stage("decode (undistort, JPEG)", pipeline.decode_task.fn, rid, str(path), params.decode)
    p = stage("phases", pipeline.phases_task.fn, d, params.phases)
    r = stage("retarget", pipeline.retarget_task.fn, d, params.retarget)
    object_params = pipeline.ObjectStageParams(task_spec=spec, objects=params.objects)
    o = stage("objects (sweep, triangulate)", pipeline.objects_task.fn, d, p, object_params)
    row_params = pipeline.RowStageParams(task_spec=spec, rows=params.rows)
    rows = stage("rows (latch, tokens)", pipeline.rows_task.fn, d, p, r, o, row_params)
    v = stage("visual (inpaint, render)", pipeline.visual_task.fn, d, o, rows, params.visual)
    stage_keys = {"decode": d, "phases": p, "retarget": r, "objects": o, "rows": rows, "visual": v}
    stage(
        "dataset (Parquet, stats)",
        pipeline.dataset_task.fn,
        "serve_bread",
        {rid: v},
        {rid: stage_keys},
        params.model_dump(mode="json"),
        params.dataset,
    )
    wall["all stages"], cpu["all stages"] = sum(wall.values()), sum(cpu.values())
    real_cpu = real_frame_decode_cpu_s()
    frames = recording.metadata.num_frames
    print(
        f"real Aria frame decode: {real_cpu * 1e3:.1f} ms CPU a frame (1408x1408 JPEG from VRS,"
        f" {SAMPLE_VRS.name})\ncolumns: wall s, wall s/min, x bare decode (wall);"
        " CPU ms a frame, x a real frame's decode (CPU)"
    )
    for name, seconds in wall.items():
        per_frame = cpu[name] / frames
        print(
            f"{name:<28}{seconds:8.2f} s {seconds / minutes:8.1f} s/min {seconds / bare_s:6.2f}x"
            f" {per_frame * 1e3:7.2f} ms {per_frame / real_cpu:6.2f}x"
        )
    beyond = (cpu["all stages"] - bare_cpu) / frames
    print(
        f"beyond decode: {beyond * 1e3:.2f} ms CPU a frame = {beyond / real_cpu:.2f}x a real"
        " frame's decode (target <= 0.5x)"
    )
    total = wall["all stages"]

    os.environ["HUMANEGO_DATA_DIR"] = str(work / "flow")
    settings = get_settings()
    register_frames_recording(settings, path)
    with use_server():  # a local server, started before the timings
        flow(name="warm-up")(lambda: None)()
        _, cold_s, _ = _timed(preprocess, "serve_bread", None, None)
        _, warm_s, _ = _timed(preprocess, "serve_bread", None, None)
    print(
        f"{'flow, cold':<28}{cold_s:8.2f} s {cold_s / minutes:8.1f} s/min {cold_s / bare_s:6.2f}x"
    )
    print(
        f"{'flow, unchanged rerun':<28}{warm_s:8.2f} s {warm_s / minutes:8.1f} s/min"
        f" {warm_s / bare_s:6.2f}x   ({100 * warm_s / cold_s:.1f}% of cold)"
    )
    print(f"whole / bare decode: {total / bare_s:.2f}x (stages), {cold_s / bare_s:.2f}x (flow)")


if __name__ == "__main__":
    main()
