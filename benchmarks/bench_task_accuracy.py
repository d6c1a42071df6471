"""Preprocessing accuracy on synthetic recordings of one task, against their ground truth
(issue 30's acceptance for Downstack Cups; any simulated task).

Generates N uploads (`sim_eval.synth`, default noise), runs the stages in process (as
benchmarks/bench_preprocess.py does) and prints, per recording and pooled:
- phases: the share of the script's manipulation frames kept in episodes, and of kept frames
  that are manipulation;
- retargeting: the right gripper's position and rotation against the gripper retargeted from
  the true landmarks (what the noise and the filters cost), median (and the position's 95th
  percentile) over kept frames, issue 4's measures;
- objects: each object's position error at the sweep, and through the kept frames (latched,
  pushed), median; an identity swap is an estimate nearer another object's true position;
- the active anchor against the script's sub-task (the pushed object until its push ends, then
  the held one), over kept frames;
- a hinged part's (Adjust Table's handle): the share of the script's grasp frames kept (the
  whole turn should be manipulation), and its axis as latching estimates it
  (`tasks.latching.fit_circle` on the pinch path while closed) against the scene's joint axis.
Run: `.venv/bin/python -m benchmarks.bench_task_accuracy --task downstack_cups --recordings 20`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def _gt(upload: Path) -> tuple[dict, dict[str, np.ndarray]]:
    import pyarrow.parquet as pq

    scene = json.loads((upload / "ground_truth" / "scene.json").read_text())
    table = pq.read_table(upload / "ground_truth" / "frames.parquet").to_pydict()
    return scene, {k: np.asarray(v) for k, v in table.items()}


def score(upload: Path, task: str) -> dict[str, object]:
    """Run the stages on one upload and score them against its ground truth."""
    from schemas.geometry import rotation_angle
    from schemas.task_specs import get_task_spec
    from tasks import pipeline
    from tasks.latching import fit_circle
    from tasks.retarget import gripper_pose_from_keypoints
    from tests.fixtures.synthetic import stage_keys

    spec = get_task_spec(task)
    keys = stage_keys(upload, spec)
    d, r, o, rows_key = keys["decode"], keys["retarget"], keys["objects"], keys["rows"]
    scene, gt = _gt(upload)
    names = [obj.name for obj in spec.objects]
    true = {n: gt[f"{n}_T_world"].reshape(-1, 4, 4) for n in names}
    manip = gt["phase"] == "manipulation"

    sweep = pipeline.load_objects(o).T_world_objects[:, :3, 3]
    first = int(np.argmax(manip))
    sweep_err = {
        n: float(np.linalg.norm(sweep[i] - true[n][first, :3, 3])) for i, n in enumerate(names)
    }
    swapped = any(
        int(np.argmin([np.linalg.norm(sweep[i] - true[m][first, :3, 3]) for m in names])) != i
        for i in range(len(names))
    )

    kept = np.zeros(len(manip), bool)
    moved_m = 0.0  # how far latching moved any object
    track_err = {n: [] for n in names}
    anchor_ok: list[bool] = []
    ee_err: list[float] = []
    ee_rot_deg: list[float] = []
    retarget = pipeline.load_retarget(r)
    lm_true = gt["right_landmarks_world"].reshape(len(manip), 21, 3)
    pushes = {name: (a, b) for name, a, b in scene.get("push_ns", [])}
    pinch: list[np.ndarray] = []  # the right gripper's closed positions, world
    for rows in pipeline.load_rows(rows_key):
        frames = np.arange(rows.first_frame, rows.last_frame + 1)
        kept[frames] = True
        T_world = rows.T_world_ref @ rows.T_ref_objects  # (n, M, 4, 4)
        moved_m = max(moved_m, float(np.ptp(T_world[..., :3, 3], axis=0).max()))
        for i, n in enumerate(names):
            track_err[n] += np.linalg.norm(
                T_world[:, i, :3, 3] - true[n][frames, :3, 3], axis=-1
            ).tolist()
        t = rows.timestamps_ns
        script = np.full(len(t), names.index(spec.anchor_sequence[-1]))
        for name, (_, end) in pushes.items():
            script[t < end] = names.index(name)
        anchor_ok += (rows.anchor_index == script)[manip[frames]].tolist()
        valid = retarget.valid[frames, 1]
        ref = np.stack([gripper_pose_from_keypoints(lm) for lm in lm_true[frames][valid]])
        est = retarget.T_world_ee[frames, 1][valid]
        ee_err += np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=-1).tolist()
        ee_rot_deg += np.rad2deg(rotation_angle(est[:, :3, :3], ref[:, :3, :3])).tolist()
        pinch.append(retarget.T_world_ee[frames[rows.grasp_closed[:, 1]], 1, :3, 3])
    hinges = {
        j["object"]: np.asarray(j["axis_world"])
        for j in scene["layout"].get("joints", [])
        if j["kind"] == "hinge"
        and j.get("object") in [spec.objects[i].name for i in spec.hinged_indices]
    }
    axis_err = {}
    for name, axis in hinges.items():
        circle = fit_circle(np.concatenate(pinch)) if pinch else None
        axis_err[name] = (
            float(np.rad2deg(np.arccos(min(abs(circle.normal @ axis), 1.0))))
            if circle is not None else float("nan")
        )  # fmt: skip
    grasp = scene.get("grasp_ns")
    t_all = pipeline.load_decoded(d).arrays.timestamps_ns
    grasped = (t_all >= grasp[0]) & (t_all <= grasp[1]) if grasp else np.zeros(len(t_all), bool)
    return {
        "axis_err_deg": axis_err,
        "moved_m": moved_m,
        "grasp_kept": float(kept[grasped].mean()) if grasped.any() else float("nan"),
        "manip_recall": float(kept[manip].mean()),
        "kept_precision": float(manip[kept].mean()) if kept.any() else 0.0,
        "retarget_median_m": float(np.median(ee_err)) if ee_err else float("nan"),
        "retarget_p95_m": float(np.percentile(ee_err, 95)) if ee_err else float("nan"),
        "retarget_rot_median_deg": float(np.median(ee_rot_deg)) if ee_rot_deg else float("nan"),
        "sweep_err_m": sweep_err,
        "track_median_m": {
            n: float(np.median(v)) if v else float("nan") for n, v in track_err.items()
        },
        "swapped": swapped,
        "anchor_agreement": float(np.mean(anchor_ok)) if anchor_ok else float("nan"),
    }


def main(argv: list[str] | None = None) -> None:
    from sim_eval.synth import SynthParams, generate_uploads

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="downstack_cups")
    parser.add_argument("--recordings", type=int, default=20)
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_accuracy_"))
    os.environ["HUMANEGO_DATA_DIR"] = str(work / "data")
    uploads = generate_uploads(
        args.task, args.recordings, args.seed, work / "inbox", params=SynthParams()
    )
    results = []
    for upload in uploads:
        try:
            result = score(upload, args.task)
        except Exception as error:  # a recording preprocessing leaves out counts, and is named
            print(f"{upload.name}: left out: {error}")
            continue
        results.append(result)
        track = " ".join(f"{n}={1000 * v:.1f}" for n, v in result["track_median_m"].items())
        sweep = " ".join(f"{n}={1000 * v:.1f}" for n, v in result["sweep_err_m"].items())
        retarget_mm = 1000 * result["retarget_median_m"]
        print(
            f"{upload.name}: manip recall {result['manip_recall']:.3f} precision"
            f" {result['kept_precision']:.3f} | retarget {retarget_mm:.1f} mm"
            f" | sweep mm {sweep} | tracked median mm {track} | swap {result['swapped']}"
            f" | anchor {result['anchor_agreement']:.3f}"
            + "".join(f" | {n} axis {v:.2f} deg" for n, v in result["axis_err_deg"].items())
            + f" | grasp kept {result['grasp_kept']:.3f}"
        )
    if not results:
        return
    names = list(results[0]["track_median_m"])
    print(f"\n{len(results)}/{len(uploads)} recordings preprocessed")
    for n in names:
        sweep = 1000 * np.median([r["sweep_err_m"][n] for r in results])
        track = 1000 * np.median([r["track_median_m"][n] for r in results])
        worst = 1000 * max(r["track_median_m"][n] for r in results)
        print(f"{n:<16} sweep median {sweep:5.1f} mm  tracked median {track:5.1f} mm", end="")
        print(f"  worst recording {worst:5.1f} mm")
    anchor = [r["anchor_agreement"] for r in results]
    print(f"identity swaps: {sum(r['swapped'] for r in results)}")
    print(f"anchor agreement, manipulation frames: {np.mean(anchor):.3f} mean", end="")
    print(f", {min(anchor):.3f} worst")
    recall = np.mean([r["manip_recall"] for r in results])
    precision = np.mean([r["kept_precision"] for r in results])
    print(f"manipulation recall {recall:.3f}, kept precision {precision:.3f}")
    print(
        f"retarget median {1000 * np.median([r['retarget_median_m'] for r in results]):.1f} mm,"
        f" worst recording's 95th percentile {1000 * max(r['retarget_p95_m'] for r in results):.1f}"
        f" mm, rotation median {np.median([r['retarget_rot_median_deg'] for r in results]):.1f}"
        " deg"
    )
    latched = sum(r["moved_m"] > 0.01 for r in results)
    print(f"recordings in which latching moved an object: {latched}/{len(results)}")
    kept = [r["grasp_kept"] for r in results]
    print(f"grasp frames kept: {np.nanmean(kept):.3f} mean, {np.nanmin(kept):.3f} worst")
    for n in results[0]["axis_err_deg"]:
        err = [r["axis_err_deg"][n] for r in results]
        print(f"{n} axis error: median {np.median(err):.2f} deg, worst {max(err):.2f} deg")


if __name__ == "__main__":
    main()
