"""Chunk position-error floor (issue 6): how close any single-frame policy can come to the
synthetic demonstrator's next 50 frames, against a trained run's held-out error.

The floor (sim_eval/predictability.py) is estimated at the validation frames the offline
metrics use, on the demonstrations rescripted from the uploads' names, at each kernel radius
of `FloorParams.radii`. With `--run`, the run's EMA policy is evaluated on the frames each
radius covers, as the offline metrics evaluate it (tasks/policy/train.py `offline_metrics`).
The bench prints both floors, the run's errors over the same frames and their ratios, and the
issue's 2 cm target against the sampler floor.

Run: `humanego bench chunk_floor --run RUN` or `--dataset ID` (about a minute per validation
episode at the default 3000 demonstrations per scene).
"""

from __future__ import annotations

import argparse

import numpy as np

from schemas.errors import HumanEgoError

ISSUE_TARGET_MM = 20.0


def main() -> None:
    try:
        _bench()
    except HumanEgoError as error:  # one error line, as the CLI gives
        raise SystemExit(f"error: {error}") from None


def _bench() -> None:
    import torch

    from schemas.constants import CHUNK_SIZE
    from sim_eval.predictability import FloorParams, chunk_floor
    from sim_eval.synth import SynthParams, upload_episode_seed
    from storage.datasets import open_registered_dataset
    from storage.registry.db import Registry
    from storage.settings import get_settings
    from storage.training_runs import training_run
    from tasks.policy.config import PolicyConfig
    from tasks.policy.data import load_policy_data, validation_frames
    from tasks.policy.inference import Policy
    from tasks.policy.train import offline_metrics

    parser = argparse.ArgumentParser(prog="humanego bench chunk_floor", description=__doc__)
    parser.add_argument("--run", help="a training run: its dataset and EMA policy")
    parser.add_argument("--dataset", help="a dataset of synthetic uploads (without --run)")
    parser.add_argument("--demos", type=int, default=FloorParams().demos)
    args = parser.parse_args()
    with Registry.from_settings(get_settings()) as registry:
        policy = None
        dataset_id = args.dataset
        if args.run:
            run = training_run(registry, args.run)
            if run.checkpoint is None:
                raise HumanEgoError(f"--run {args.run}: no checkpoint yet")
            dataset_id, policy = run.dataset_id, Policy.load(run.checkpoint)
        if dataset_id is None:
            raise HumanEgoError("give --run RUN or --dataset ID")
        val_samples = (policy.config if policy else PolicyConfig()).train.val_max_samples
        dataset = open_registered_dataset(registry, dataset_id)
        data = load_policy_data(dataset.path)
        rows = validation_frames(data, val_samples)
        table = dataset.frames.to_table(columns=["index", "episode_index", "frame_index"])
        table = table.sort_by("index")
        episode_of = table.column("episode_index").to_numpy()[rows]
        frame_of = table.column("frame_index").to_numpy()[rows]
        episodes = dataset.episodes.to_pydict()
        synth = SynthParams()
        params = FloorParams(demos=args.demos)
        rng = np.random.default_rng(0)
        shape = (len(params.radii), len(rows))
        mean, sampled = np.full(shape, np.nan), np.full(shape, np.nan)
        for e in np.unique(episode_of):
            k = episodes["episode_index"].index(int(e))
            recording = registry.recording(episodes["recording_id"][k])
            upload = upload_episode_seed(recording.original_name) if recording else None
            if upload is None:
                raise HumanEgoError(f"dataset {dataset_id}: episode {e} is not a synthetic upload")
            here = episode_of == e
            floors = chunk_floor(
                *upload,
                episodes["first_frame"][k] + frame_of[here],
                rng,
                fps=synth.fps,
                horizon=CHUNK_SIZE,
                params=params,
                condition=synth.condition,
                demo_params=synth.demo,
                end=episodes["last_frame"][k] + 1,
            )
            for r, floor in enumerate(floors.values()):
                mean[r, here], sampled[r, here] = floor.mean_m, floor.sampled_m
            print(f"episode {e} ({recording.original_name}): {here.sum()} frames", flush=True)
    print(
        f"dataset {dataset_id}: {len(rows)} validation frames, {args.demos} demonstrations "
        "per scene; floors and the run's errors over the frames each kernel radius covers"
    )
    for r, radius in enumerate(params.radii):
        covered = np.isfinite(mean[r])
        run_mm = {}
        if policy is not None and covered.any():
            run_mm = offline_metrics(
                policy.model, data, policy.norm, rows[covered], policy.config, torch.device("cpu")
            )
        print(f"radius {radius}: {covered.sum()} frames covered")
        for label, floors, key in (
            ("a deterministic prediction", mean, "plan_position_error_mm"),
            ("a perfect sampler from noise", sampled, "position_error_mm"),
        ):
            floor_mm = 1000 * float(np.nanmean(floors[r]))
            line = f"  floor of {label}: {floor_mm:.1f} mm"
            if r < len(params.radii) - 1:
                wide_mm = 1000 * float(np.nanmean(floors[-1][covered]))
                line += f" (radius {params.radii[-1]} on these frames: {wide_mm:.1f} mm)"
            if key in run_mm:
                line += f"; run {key} {run_mm[key]:.1f} mm = {run_mm[key] / floor_mm:.2f}x"
            print(line)
    widest = 1000 * float(np.nanmean(sampled[-1]))
    covered = int(np.isfinite(sampled[-1]).sum())
    print(
        f"issue 6's {ISSUE_TARGET_MM:.0f} mm target = {ISSUE_TARGET_MM / widest:.2f}x the "
        f"sampler floor at radius {params.radii[-1]}, over {covered} of {len(rows)} frames"
        + ("" if covered == len(rows) else " (the sparse frames left out: more --demos cover more)")
    )


if __name__ == "__main__":
    main()
