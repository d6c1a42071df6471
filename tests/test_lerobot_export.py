"""`humanego export ID --format lerobot` (storage/lerobot_export.py): the LeRobot v3.0 layout read
back with pyarrow, and with the real `LeRobotDataset` in its own environment (.venv-lerobot)."""

from __future__ import annotations

import io
import json
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from flows.cli import app
from schemas.constants import CHUNK_SIZE
from schemas.task_specs import get_task_spec
from storage.datasets import open_dataset, register_dataset
from storage.lerobot_export import (
    IMAGE_KEY,
    QUANTILES,
    VECTOR_NAMES,
    export_lerobot,
    lerobot_features,
)
from storage.registry import Registry
from storage.settings import Settings
from tasks.policy.data import load_policy_data
from tests.fixtures.datasets import write_synthetic_dataset

REPO = Path(__file__).resolve().parents[1]
LEROBOT_VENV = REPO / ".venv-lerobot"
LEROBOT_PYTHON = LEROBOT_VENV / "bin" / "python"
EPISODES, LENGTH, VAL = 12, 90, 2
TASK = get_task_spec("serve_bread").description


@pytest.fixture(scope="module")
def twelve_episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 synthetic Serve Bread episodes of 90 frames, the first two for validation (so the
    export, training episodes first, reorders them)."""
    root = tmp_path_factory.mktemp("datasets")
    return write_synthetic_dataset(
        root, episodes=EPISODES, length=LENGTH, val_episodes=VAL, val_first=True
    )


@pytest.fixture(scope="module")
def exported(twelve_episodes: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "serve_bread"
    return export_lerobot(open_dataset(twelve_episodes), out)


def _ours(dataset_dir: Path, exported: Path) -> dict[str, np.ndarray]:
    """Our frame columns as flat arrays (n, width), in the export's row order (found through
    the `humanego/` columns of its episodes)."""
    episodes = pq.read_table(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    starts = episodes["humanego/dataset_from_index"].to_pylist()
    lengths = episodes["length"].to_pylist()
    rows = np.concatenate([np.arange(a, a + n) for a, n in zip(starts, lengths, strict=True)])
    table = open_dataset(dataset_dir).frames.to_table().sort_by("index").take(rows)
    return {
        name: np.stack(table.column(name).to_numpy(zero_copy_only=False)).astype(np.float32)
        for name in VECTOR_NAMES
    } | {"jpeg": np.array(table.column("observation.image").to_pylist(), object)}


def test_export_writes_the_lerobot_v3_layout(exported: Path) -> None:
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (12, 1080, 1)
    assert info["splits"] == {"train": "0:10", "val": "10:12"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["chunks_size"] == 1000 and info["video_path"] is None
    assert info["features"] == lerobot_features()
    for name, ft in info["features"].items():
        assert ft["names"] is None or len(ft["names"]) == (
            3 if name == IMAGE_KEY else ft["shape"][0]
        )
    assert info["features"][IMAGE_KEY]["dtype"] == "image"
    assert info["features"]["action"]["names"][10] == "right.x"

    data = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet")
    assert data.column_names == list(info["features"]) and data.num_rows == 1080
    assert data.schema.field(IMAGE_KEY).type.names == ["bytes", "path"]
    assert data.column("index").to_pylist() == list(range(1080))

    episodes = pq.read_table(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    bounds = list(zip(episodes["dataset_from_index"].to_pylist(),
                      episodes["dataset_to_index"].to_pylist(), strict=True))  # fmt: skip
    assert bounds == [(90 * e, 90 * (e + 1)) for e in range(EPISODES)]
    assert episodes["tasks"].to_pylist() == [[TASK]] * EPISODES
    assert episodes["humanego/split"].to_pylist() == ["train"] * 10 + ["val"] * 2
    assert episodes["humanego/episode_index"].to_pylist() == [*range(2, 12), 0, 1]
    assert set(episodes["data/file_index"].to_pylist()) == {0}

    tasks = pd.read_parquet(exported / "meta" / "tasks.parquet")
    assert list(tasks.index) == [TASK] and tasks["task_index"].tolist() == [0]

    stats = json.loads((exported / "meta" / "stats.json").read_text())
    quantiles = {f"q{round(q * 100):02d}" for q in QUANTILES}
    assert stats.keys() == info["features"].keys()
    for name, per_stat in stats.items():
        assert per_stat.keys() == {"min", "max", "mean", "std", "count"} | quantiles
        assert per_stat["count"] == [1080]
        expected = (3, 1, 1) if name == IMAGE_KEY else tuple(info["features"][name]["shape"])
        assert np.shape(per_stat["mean"]) == expected, name
    assert 0.0 < np.min(stats[IMAGE_KEY]["mean"]) < np.max(stats[IMAGE_KEY]["max"]) <= 1.0
    # Each episode's own statistics, which LeRobot's dataset tools aggregate, add up to these.
    assert np.shape(episodes[f"stats/{IMAGE_KEY}/mean"].to_pylist()[0]) == (3, 1, 1)
    for name in ("observation.ict_mask", "timestamp"):
        means = np.array(episodes[f"stats/{name}/mean"].to_pylist())
        counts = np.array(episodes[f"stats/{name}/count"].to_pylist())
        np.testing.assert_allclose((means * counts).sum(0) / counts.sum(), stats[name]["mean"])
    assert not [p for p in exported.parent.iterdir() if p.name.startswith(".")]  # no temp left


def test_export_frames_hold_our_values_and_our_jpeg_bytes(
    exported: Path, twelve_episodes: Path
) -> None:
    data = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet")
    ours = _ours(twelve_episodes, exported)
    for name in VECTOR_NAMES:
        theirs = np.stack(data.column(name).to_numpy(zero_copy_only=False))
        np.testing.assert_array_equal(theirs, ours[name], err_msg=name)
    jpegs = [row["bytes"] for row in data.column(IMAGE_KEY).to_pylist()]
    assert jpegs == list(ours["jpeg"])  # passed through, not re-encoded
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    our_stats = open_dataset(twelve_episodes).stats  # the same masked statistics as ours
    np.testing.assert_allclose(stats["action"]["mean"], our_stats["action"]["mean"], atol=1e-6)


@pytest.mark.skipif(
    not any(LEROBOT_VENV.glob(".installed-*")),  # scripts/lerobot_venv.sh's mark of a whole one
    reason="no .venv-lerobot: scripts/lerobot_venv.sh makes it (scripts/test.sh runs it first)",
)
def test_lerobot_dataset_opens_the_export_and_slices_our_action_chunk(
    exported: Path, twelve_episodes: Path, tmp_path: Path
) -> None:
    """The real `LeRobotDataset`: length, features, fps, episode boundaries and one frame equal
    ours, and its `delta_timestamps` slice is our K-step action chunk, padded past the end."""
    index = 10 * LENGTH + 70  # frame 70 of the first validation episode (our episode 0)
    out = tmp_path / "lerobot.npz"
    env = {"HF_HOME": str(tmp_path / "hf"), "PATH": "/usr/bin:/bin"}
    script = REPO / "tests" / "lerobot_roundtrip.py"
    run = subprocess.run(
        [str(LEROBOT_PYTHON), str(script), str(exported), str(out), str(index), str(CHUNK_SIZE)],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    got = np.load(out)
    meta = json.loads(str(got["meta"]))
    assert (meta["length"], meta["fps"], meta["num_episodes"]) == (1080, 30, EPISODES)
    features = {k: {**ft, "shape": list(ft["shape"])} for k, ft in meta["features"].items()}
    assert features == lerobot_features()
    assert meta["episodes"] == [[LENGTH * e, LENGTH * (e + 1)] for e in range(EPISODES)]
    assert meta["task"] == TASK

    ours = _ours(twelve_episodes, exported)
    for name in VECTOR_NAMES:
        np.testing.assert_array_equal(got[f"frame/{name}"], ours[name][index], err_msg=name)
    assert got["frame/index"] == index and got["frame/episode_index"] == 10
    assert got["frame/frame_index"] == 70
    np.testing.assert_allclose(got["frame/timestamp"], 70 / 30, rtol=1e-6)
    image = np.asarray(Image.open(io.BytesIO(ours["jpeg"][index])).convert("RGB"))
    their_image = np.round(got[f"frame/{IMAGE_KEY}"] * 255).astype(np.uint8).transpose(1, 2, 0)
    np.testing.assert_array_equal(their_image, image)

    data = load_policy_data(twelve_episodes)
    rows, valid = data.chunk_rows(np.array([70]), CHUNK_SIZE)  # 20 steps left in the episode
    np.testing.assert_array_equal(got["chunk"], data.action[rows[0]])
    np.testing.assert_array_equal(got["chunk_is_pad"], ~valid[0])
    assert got["chunk_is_pad"].sum() == CHUNK_SIZE - 20


def test_export_command_refuses_an_unknown_id_or_a_non_empty_folder_in_one_line(
    data_settings: Settings, twelve_episodes: Path, tmp_path: Path
) -> None:
    with Registry.from_settings(data_settings) as registry:
        register_dataset(registry, open_dataset(twelve_episodes))
    dataset_id = twelve_episodes.name
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    for args, says in [
        (["nope", "--out", str(tmp_path / "a")], "error: dataset 'nope': not in the registry"),
        ([dataset_id, "--out", str(full)], f"error: {full}: not an empty folder"),
    ]:
        result = CliRunner().invoke(app, ["export", *args, "--format", "lerobot"])
        assert result.exit_code == 1
        assert result.stderr.startswith(says) and result.stderr.count("\n") == 1, result.stderr
    assert [p.name for p in full.iterdir()] == ["keep.txt"]
    assert not (tmp_path / "a").exists()

    empty = tmp_path / "empty"
    empty.mkdir()  # an empty folder is a valid target
    done = CliRunner().invoke(
        app, ["export", dataset_id, "--format", "lerobot", "--out", str(empty)]
    )
    assert done.exit_code == 0, done.output
    assert done.stdout.strip() == str(empty) and (empty / "meta" / "info.json").is_file()
