"""Workers on several machines: ingest and preprocess with the data dir on S3 (moto, 127.0.0.1)
and the registry on the local PostgreSQL.

Machine A ingests synthetic uploads and preprocesses them; the raw store, every stage artefact
and the dataset end up in the bucket, and nothing of them in A's local folder. Machine B (a fresh
cache folder) finds every stage cached in the bucket, and a fresh process reads the dataset back
from the bucket alone.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from flows.ingest import ingest
from flows.preprocess import preprocess
from storage.datasets import Dataset, open_registered_dataset
from storage.registry import Registry
from storage.settings import get_settings
from tasks.pipeline import STAGES

READ_BACK = """
import hashlib, json
from storage.datasets import open_registered_dataset
from storage.registry import Registry
from storage.settings import get_settings
from tasks.recordings import open_recording
settings = get_settings()
with Registry.from_settings(settings) as registry:
    dataset = open_registered_dataset(registry, {dataset_id!r})
    rows = registry.recordings()
images = dataset.frames.to_table(columns=["observation.image"]).column(0).to_pylist()
recordings = {{
    r.id: open_recording(settings.store("raw").local_path(r.raw_path)).metadata.num_frames
    for r in rows
}}
print(json.dumps({{
    "path": str(dataset.path),
    "frames": dataset.frames.count_rows(),
    "images_sha256": hashlib.sha256(b"".join(images)).hexdigest(),
    "recording_frames": recordings,
}}))
"""


def _images_sha256(dataset: Dataset) -> str:
    images = dataset.frames.to_table(columns=["observation.image"]).column(0).to_pylist()
    return hashlib.sha256(b"".join(images)).hexdigest()


@pytest.mark.slow
@pytest.mark.postgres
def test_ingest_and_preprocess_on_s3_and_a_second_machine_reads_the_dataset_back(
    prefect_harness,
    s3_data_dir: str,
    postgres_url: str,
    synthetic_uploads: Callable[..., list[Path]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import s3fs

    local = tmp_path / "machine-a"
    monkeypatch.setenv("HUMANEGO_DATA_DIR", s3_data_dir)
    monkeypatch.setenv("HUMANEGO_LOCAL_DIR", str(local))
    monkeypatch.setenv("HUMANEGO_CACHE_DIR", str(tmp_path / "cache-a"))
    monkeypatch.setenv("HUMANEGO_DATABASE_URL", postgres_url)  # what several machines share
    monkeypatch.setenv("HUMANEGO_UPLOAD_QUIET_S", "0")
    uploads = synthetic_uploads(2, seed=11)  # the same uploads as test_task_runners
    for upload in uploads:
        shutil.copytree(upload, local / "inbox" / "serve_bread" / upload.name)

    ingested = ingest()
    assert ingested.accepted == 2, ingested
    ids = sorted(r.recording_id for r in ingested.results)
    summary = preprocess(task="serve_bread")
    assert summary.recordings == ids and summary.frames > 0, summary
    assert summary.dataset_path == f"{s3_data_dir}/datasets/{summary.dataset_id}"

    bucket = s3fs.S3FileSystem(skip_instance_cache=True)
    root = s3_data_dir.removeprefix("s3://")
    for rid in ids:
        assert bucket.isfile(f"{root}/raw/{rid}/.complete")
        assert bucket.isfile(f"{root}/raw/{rid}/ingest.json")
    for stage in STAGES:
        keys = [p.rsplit("/", 1)[-1] for p in bucket.ls(f"{root}/artefacts/{stage.name}")]
        assert len(keys) == 2, (stage.name, keys)
        for key in keys:
            assert bucket.isfile(f"{root}/artefacts/{stage.name}/{key}/.complete")
            assert bucket.isfile(f"{root}/artefacts/{stage.name}/{key}/prefect_result.json")
    ds = f"{root}/datasets/{summary.dataset_id}"
    assert bucket.isfile(f"{ds}/dataset.json") and bucket.isfile(f"{ds}/.complete")
    assert bucket.glob(f"{ds}/frames/part-*.parquet")
    # Nothing of the shared stores on machine A's disk but its cache.
    assert sorted(p.name for p in local.iterdir()) == ["inbox", "ingesting", "quarantine"]

    # Machine B: an empty cache; every stage is a cache hit on the records in the bucket.
    monkeypatch.setenv("HUMANEGO_CACHE_DIR", str(tmp_path / "cache-b"))
    again = preprocess(task="serve_bread")
    assert again.dataset_id == summary.dataset_id
    with Registry.from_settings(get_settings()) as registry:
        dataset = open_registered_dataset(registry, summary.dataset_id)
    assert dataset.path.is_relative_to(tmp_path / "cache-b")
    expected = _images_sha256(dataset)

    # And a fresh process with yet another cache reads the dataset from the bucket alone.
    monkeypatch.setenv("HUMANEGO_CACHE_DIR", str(tmp_path / "cache-c"))
    out = subprocess.run(
        [sys.executable, "-c", READ_BACK.format(dataset_id=summary.dataset_id)],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).parents[1],
    )
    read = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(read["path"]).is_relative_to(tmp_path / "cache-c")
    assert read["frames"] == summary.frames
    assert read["images_sha256"] == expected
    # The raw recordings too: downloaded into the fresh cache and opened by the reader.
    with Registry.from_settings(get_settings()) as registry:
        assert read["recording_frames"] == {r.id: r.frames for r in registry.recordings()}
    assert all(any((tmp_path / "cache-c").glob(f"*/raw/{rid}/*")) for rid in ids)
