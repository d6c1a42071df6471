"""`humanego preview --dataset ID --episode N`: one dataset episode through the visual stage.

The dataset holds only the final policy image, so the preview re-runs the visual stage
(tasks/visual.py) on the episode's decode and rows artefacts, which the dataset's stage keys
name (`<recording_id>/<stage>`), and writes raw | mask | inpainted | rendered side by side as
MP4 plus a Rerun `.rrd`. `flows/cli/synth.py`'s `preview` command dispatches here.
"""

from __future__ import annotations

from pathlib import Path

from flows.cli.app import open_registry
from schemas.errors import NotFoundError
from storage.datasets import open_registered_dataset


def preview_dataset_episode(dataset_id: str, episode: int, out: Path | None) -> tuple[Path, Path]:
    """Write `<out>/<dataset_id>_episode_<N>.mp4` and `.rrd`; returns both paths."""
    from tqdm import tqdm

    from tasks.pipeline import load_decoded, load_objects, load_rows
    from tasks.visual import VisualParams, episode_visual_frames, write_episode_preview

    with open_registry() as registry:
        dataset = open_registered_dataset(registry, dataset_id)
    metas = [m for m in dataset.episodes.to_pylist() if m["episode_index"] == episode]
    if not metas:
        raise NotFoundError(
            f"dataset {dataset_id}: no episode {episode} "
            f"(it has episodes 0..{dataset.info.num_episodes - 1})"
        )
    meta = metas[0]
    keys = {stage: dataset.info.stage_keys[f"{meta['recording_id']}/{stage}"] for stage in
            ("decode", "objects", "rows")}  # fmt: skip
    decoded = load_decoded(keys["decode"])
    rows = next(r for r in load_rows(keys["rows"]) if r.first_frame == meta["first_frame"])
    # The sweep frames the objects stage used (paper E.1) give the plates, and the dataset's
    # own visual parameters the images, so the preview shows exactly the dataset's images.
    sweep = load_objects(keys["objects"]).sweep_frames
    visual = VisualParams.model_validate(dataset.info.stage_params.get("visual", {}))
    frames = episode_visual_frames(decoded, rows, sweep, visual)
    folder = out or Path.cwd()
    name = f"{dataset_id}_episode_{episode}"
    mp4, rrd = folder / f"{name}.mp4", folder / f"{name}.rrd"
    write_episode_preview(
        tqdm(frames, total=rows.length, desc=f"episode {episode}"), mp4, rrd, dataset.info.fps
    )
    return mp4, rrd
