"""The chunk-error floor of the synthetic demonstrations (sim_eval/predictability.py, issue 6):
uncertain where the script is about to draw a dwell or a via point, near zero where the hand
holds still, the replayed draws script the same demonstration, and `humanego bench
chunk_floor` gets its own options."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from flows.cli import app
from sim_eval.predictability import (
    FloorParams,
    _ReplayedDraws,
    chunk_floor,
    manipulation_frames,
)
from sim_eval.synth import SynthParams, episode_name, upload_episode_seed
from sim_eval.tasks import get_task
from storage.datasets import open_dataset, register_dataset
from storage.registry import Registry
from storage.settings import Settings

FPS = SynthParams().fps
SERVE = get_task("serve_bread")


def _episode(seed: int):
    rng = np.random.default_rng(seed)
    layout = SERVE.sample_layout(rng, None)
    recording = _ReplayedDraws(rng)
    return layout, recording, SERVE.script(layout, recording, None)


def test_replayed_draws_script_the_recorded_demonstration() -> None:
    layout, recording, demo = _episode(3)
    replay = _ReplayedDraws(np.random.default_rng(99), recording.log)
    again = SERVE.script(layout, replay, None)
    t = np.arange(0.0, demo.duration_s, 1 / FPS)
    assert np.array_equal(again.pinch_pose(t)[0], demo.pinch_pose(t)[0])
    # Redrawing the last draw (the hand's slow wander) changes the pinch track.
    fresh = _ReplayedDraws(
        np.random.default_rng(99), recording.log, frozenset([len(recording.log) - 1])
    )
    other = SERVE.script(layout, fresh, None)
    assert not np.allclose(other.pinch_pose(t)[0], demo.pinch_pose(t)[0])


def test_floor_is_wide_before_the_reach_and_near_zero_in_the_final_hold() -> None:
    task, seed = upload_episode_seed(episode_name("serve_bread", 200, 19))
    _, _, demo = _episode(seed)
    hold_start = demo.hand_keys[-2].t  # the hand is back at rest until the recording ends
    before_reach = manipulation_frames(demo, FPS)[:3]
    hold = np.arange(int(hold_start * FPS) + 2, int(demo.duration_s * FPS) - 10, 8)
    (floor,) = chunk_floor(
        task,
        seed,
        np.concatenate([before_reach, hold]),
        np.random.default_rng(0),
        fps=FPS,
        horizon=50,
        params=FloorParams(demos=300, radii=(3.0,)),
    ).values()
    assert floor.coverage == 1.0
    # When the reach starts (a 0-0.3 s dwell) and where it goes (via points jittered by 5 cm)
    # are the script's, not the frame's: tens of millimetres over the chunk.
    assert np.all(floor.mean_m[:3] > 0.02)
    # Resting after the task, only the slow wander is unknown.
    assert np.all(floor.mean_m[3:] < 0.005)
    # Two independent draws differ by more than either does from their mean.
    assert np.all(floor.sampled_m > floor.mean_m)


def test_bench_takes_its_own_options_and_refuses_a_dataset_of_real_recordings(
    data_settings: Settings, small_dataset: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    dataset = open_dataset(small_dataset)
    with Registry.from_settings(data_settings) as registry:
        register_dataset(registry, dataset)
    result = CliRunner().invoke(app, ["bench", "chunk_floor", "--dataset", dataset.info.id])
    assert result.exit_code == 1
    # The fixture's episodes have no upload in the registry, so none can be rescripted.
    assert "is not a synthetic upload" in capfd.readouterr().err
