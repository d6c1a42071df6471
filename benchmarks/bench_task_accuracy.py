"""Preprocessing accuracy on synthetic recordings of one task, against their ground truth
(issue 30's acceptance for Downstack Cups; any simulated task).

Generates N uploads (`sim_eval.synth`, default noise), runs the stages in process (as
benchmarks/bench_preprocess.py does) and prints, per recording and pooled:
- phases: the share of the script's manipulation frames kept in episodes, and of kept frames
  that are manipulation;
- retargeting, per arm the task uses: the gripper's position and rotation against the gripper
  retargeted from the true landmarks (what the noise and the filters cost), median (and the
  position's 95th percentile) over kept frames, and the closed flag's agreement with the true
  landmarks' (issue 4's measures);
- objects: each object's position error at the sweep, and through the kept frames (latched,
  pushed), median; an identity swap is an estimate nearer another object's true position;
- the active anchor against the script's sub-task (the pushed object until its push ends, then
  the held one), over kept frames;
- a hinged part's (Adjust Table's handle): the share of the script's grasp frames kept (the
  whole turn should be manipulation), and its axis as latching estimates it
  (`tasks.latching.fit_circle` on the pinch path while closed) against the scene's joint axis;
- per hand that holds something in the script (the part nearest its true pinch at its true
  grasp onset): which object latching gave that hand and when, and the held part's position
  and rotation error over the kept frames of the script's grasp, twice: latched from the sweep's
  poses (what preprocessing does) and from the true poses at the first manipulation frame (the
  latching rule alone, the sweep's error taken out).
Run: `.venv/bin/python -m benchmarks.bench_task_accuracy --task downstack_cups --recordings 20`;
`--uploads DIR` scores the task's uploads already in an inbox instead of generating them.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from schemas.constants import HANDS

os.environ.setdefault("MUJOCO_GL", "egl")


def _gt(upload: Path) -> tuple[dict, dict[str, np.ndarray]]:
    import pyarrow.parquet as pq

    scene = json.loads((upload / "ground_truth" / "scene.json").read_text())
    table = pq.read_table(upload / "ground_truth" / "frames.parquet").to_pydict()
    return scene, {k: np.asarray(v) for k, v in table.items()}


def _stat(f, values) -> float:
    return float(f(np.asarray(values, dtype=np.float64))) if len(values) else float("nan")


def _held_parts(spec, scene, gt, true, retarget, sweep, first, kept) -> dict[str, dict]:
    """Per hand that grasps in the script: the part it holds (nearest its true pinch at its true
    onset), what latching gave it, and the held part's error through the script's grasp over
    kept frames, latched from the sweep's poses and from the true poses at `first`."""
    from schemas.geometry import rotation_angle
    from tasks.dataset import RowParams, used_hands
    from tasks.latching import latch_objects
    from tasks.retarget import gripper_pose_from_keypoints

    names = [obj.name for obj in spec.objects]
    n = len(kept)
    t = gt["timestamp_ns"]
    hand_valid = used_hands(retarget.valid, spec)
    closed = retarget.grasp_closed & hand_valid
    starts = {
        "sweep": sweep.T_world_objects,
        "true": np.stack([true[name][first] for name in names]),
    }
    latched = {
        k: latch_objects(
            retarget.T_world_ee[first:],
            closed[first:],
            hand_valid[first:],
            T0,
            RowParams().latch,
            spec.pushed_indices,
            hinged=spec.hinged_indices,
            slid=spec.slid_indices,
        )
        for k, T0 in starts.items()
    }
    out = {}
    for side, key in (("left", "left_grasp_ns"), ("right", "grasp_ns")):
        if side not in spec.arms or key not in scene:
            continue
        h = HANDS.index(side)
        g0, g1 = scene[key]
        grasp = (t >= g0) & (t < g1)
        if not grasp.any():
            continue
        onset = int(np.argmax(grasp))
        pinch = gripper_pose_from_keypoints(gt[f"{side}_landmarks_world"].reshape(n, 21, 3)[onset])
        part = int(np.argmin([np.linalg.norm(true[m][onset, :3, 3] - pinch[:3, 3]) for m in names]))
        frames = np.flatnonzero(grasp & kept)
        frames = frames[frames >= first]
        c = retarget.grasp_closed[:, h]
        onsets = np.flatnonzero(c[1:] & ~c[:-1]) + 1
        ons = onsets[onsets <= g1]  # the retargeted onset before the script's release
        # How many frames the retargeted close led the script's grasp (a pre-shaped approach
        # on a thin part reads as closed), and how far the true pinch then was from the part.
        lead = int(onset - ons[-1]) if len(ons) else None
        pinch_at = gripper_pose_from_keypoints(
            gt[f"{side}_landmarks_world"].reshape(n, 21, 3)[ons[-1] if len(ons) else onset]
        )
        result = {
            "part": names[part],
            "onset_lead_frames": lead,
            "onset_distance_m": float(
                np.linalg.norm(true[names[part]][ons[-1] if len(ons) else onset, :3, 3]
                               - pinch_at[:3, 3])
            ),
        }  # fmt: skip
        for k, lat in latched.items():
            holder = lat.holder[frames - first]  # (F, M)
            held_by = [names[m] for m in range(len(names)) if (holder[:, m] == h).any()]
            T = lat.T_ref_objects[frames - first, part]
            T_true = true[names[part]][frames]
            err = np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=-1)
            rot = np.rad2deg(rotation_angle(T[:, :3, :3], T_true[:, :3, :3]))
            result[k] = {
                "latched": held_by,
                "held_share": float((holder[:, part] == h).mean()) if len(frames) else 0.0,
                "err_median_m": _stat(np.median, err),
                "err_max_m": _stat(np.max, err),
                "within_1cm": _stat(np.mean, err <= 0.01),
                "rot_median_deg": _stat(np.median, rot),
                "moved_m": float(np.linalg.norm(T_true[:, :3, 3] - T_true[0, :3, 3], axis=-1).max())
                if len(frames)
                else 0.0,
            }
        out[side] = result
    return out


def score(upload: Path, task: str) -> dict[str, object]:
    """Run the stages on one upload and score them against its ground truth."""
    from schemas.geometry import rotation_angle
    from schemas.task_specs import get_task_spec
    from tasks import pipeline
    from tasks.latching import fit_circle
    from tasks.retarget import grasp_from_landmarks, gripper_pose_from_keypoints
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
    arms = [h for h in HANDS if h in spec.arms]
    ee_err: dict[str, list[float]] = {h: [] for h in arms}
    ee_rot_deg: dict[str, list[float]] = {h: [] for h in arms}
    grasp_ok: dict[str, list[bool]] = {h: [] for h in arms}
    retarget = pipeline.load_retarget(r)
    rp = pipeline.PreprocessParams().retarget
    lm_true = {h: gt[f"{h}_landmarks_world"].reshape(len(manip), 21, 3) for h in arms}
    closed_true = {
        h: grasp_from_landmarks(lm_true[h], rp.d_min_m, rp.d_max_m) < rp.closed_below for h in arms
    }
    pushes = {name: (a, b) for name, a, b in scene.get("push_ns", [])}
    sequence = [names.index(a) for a in spec.anchor_sequence]
    grasped_at = {}  # part index -> the script's grasp onset (ns), the part nearest the pinch
    for side, key in (("left", "left_grasp_ns"), ("right", "grasp_ns")):
        if side in spec.arms and key in scene:
            onset = int(np.searchsorted(gt["timestamp_ns"], scene[key][0]))
            pinch = gripper_pose_from_keypoints(lm_true[side][min(onset, len(manip) - 1)])
            dist = [np.linalg.norm(true[m][onset, :3, 3] - pinch[:3, 3]) for m in names]
            grasped_at[int(np.argmin(dist))] = scene[key][0]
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
        for k in range(1, len(sequence)):  # a grasped anchor taken while the one before is held
            if sequence[k] in grasped_at and sequence[k - 1] in grasped_at:
                script[(t < grasped_at[sequence[k]]) & (script == sequence[k])] = sequence[k - 1]
        anchor_ok += (rows.anchor_index == script)[manip[frames]].tolist()
        for h in arms:
            side = HANDS.index(h)
            valid = retarget.valid[frames, side]
            ref = gripper_pose_from_keypoints(lm_true[h][frames][valid])
            est = retarget.T_world_ee[frames, side][valid]
            ee_err[h] += np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=-1).tolist()
            ee_rot_deg[h] += np.rad2deg(rotation_angle(est[:, :3, :3], ref[:, :3, :3])).tolist()
            closed = retarget.grasp_closed[frames, side][valid]
            grasp_ok[h] += (closed == closed_true[h][frames][valid]).tolist()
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
    held = _held_parts(spec, scene, gt, true, retarget, pipeline.load_objects(o), first, kept)
    return {
        "held": held,
        "axis_err_deg": axis_err,
        "moved_m": moved_m,
        "grasp_kept": float(kept[grasped].mean()) if grasped.any() else float("nan"),
        "manip_recall": float(kept[manip].mean()),
        "kept_precision": float(manip[kept].mean()) if kept.any() else 0.0,
        "retarget": {
            h: {
                "median_m": _stat(np.median, ee_err[h]),
                "p95_m": _stat(lambda v: np.percentile(v, 95), ee_err[h]),
                "rot_median_deg": _stat(np.median, ee_rot_deg[h]),
                "grasp_agreement": _stat(np.mean, grasp_ok[h]),
            }
            for h in arms
        },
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
    parser.add_argument("--uploads", type=Path, help="an inbox whose <task>/ uploads to score")
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_accuracy_"))
    os.environ["HUMANEGO_DATA_DIR"] = str(work / "data")
    if args.uploads is not None:
        folder = args.uploads / args.task
        uploads = sorted(p for p in folder.iterdir() if p.is_dir())[: args.recordings]
    else:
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
        retarget = " ".join(
            f"{h}={1000 * v['median_m']:.1f}/{v['grasp_agreement']:.3f}"
            for h, v in result["retarget"].items()
        )
        held = "".join(
            f" | {h} holds {v['part']} (close leads {v['onset_lead_frames']} frames,"
            f" {1000 * v['onset_distance_m']:.0f} mm off): latched {v['sweep']['latched']}"
            f" {1000 * v['sweep']['err_median_m']:.1f} mm, from true poses"
            f" {1000 * v['true']['err_median_m']:.1f} mm"
            for h, v in result["held"].items()
        )
        print(
            f"{upload.name}: manip recall {result['manip_recall']:.3f} precision"
            f" {result['kept_precision']:.3f} | retarget mm/grasp {retarget}"
            f" | sweep mm {sweep} | tracked median mm {track} | swap {result['swapped']}"
            f" | anchor {result['anchor_agreement']:.3f}"
            + "".join(f" | {n} axis {v:.2f} deg" for n, v in result["axis_err_deg"].items())
            + f" | grasp kept {result['grasp_kept']:.3f}"
            + held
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
    for h in results[0]["retarget"]:
        v = [r["retarget"][h] for r in results]
        print(
            f"{h} retarget median {1000 * np.median([x['median_m'] for x in v]):.1f} mm,"
            f" worst recording's 95th percentile {1000 * max(x['p95_m'] for x in v):.1f} mm,"
            f" rotation median {np.median([x['rot_median_deg'] for x in v]):.1f} deg,"
            f" grasp agreement {np.mean([x['grasp_agreement'] for x in v]):.3f} mean,"
            f" {min(x['grasp_agreement'] for x in v):.3f} worst"
        )
    for h in sorted({h for r in results for h in r["held"]}):
        v = [r["held"][h] for r in results if h in r["held"]]
        lead = [x["onset_lead_frames"] for x in v if x["onset_lead_frames"] is not None]
        off = np.median([x["onset_distance_m"] for x in v])
        print(
            f"{h} hand holds {sorted({x['part'] for x in v})}; its close leads the script's grasp"
            f" by {np.median(lead):.0f} frames median, the pinch then {1000 * off:.0f} mm from it"
        )
        for k in ("sweep", "true"):
            w = [x[k] for x in v]
            right = sum(x["part"] in x[k]["latched"] and len(x[k]["latched"]) == 1 for x in v)
            print(
                f"  latched from the {k} poses: the right part in {right}/{len(v)}, held"
                f" {np.mean([x['held_share'] for x in w]):.3f} of its grasp frames; error"
                f" median {1000 * np.median([x['err_median_m'] for x in w]):.1f} mm, worst"
                f" recording's max {1000 * max(x['err_max_m'] for x in w):.1f} mm, within 1 cm"
                f" {np.mean([x['within_1cm'] for x in w]):.3f} of frames, rotation median"
                f" {np.median([x['rot_median_deg'] for x in w]):.1f} deg (the part moved up to"
                f" {1000 * np.median([x['moved_m'] for x in w]):.0f} mm)"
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
