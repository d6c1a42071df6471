"""Inbox ingest: raw store, quarantine, registry rows, claims across processes, flow and CLI."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flows.cli import app
from storage.raw_store import hash_upload, move_entry, sanitise_name
from storage.registry import Registry
from storage.settings import Settings
from tasks.ingest import (
    STAGING,
    IngestResult,
    discover_uploads,
    ingest_upload,
    is_complete,
    reconcile,
)
from tests.fixtures.recordings import ARIA_UPLOAD_NAME, BAD_INPUTS, BadInput, broken_upload

REPO = Path(__file__).resolve().parents[1]
TASK = "serve_bread"


def _copy_into(upload: Path, folder: Path) -> None:
    """Put an upload folder's entries (an Aria pair) into an inbox task folder."""
    folder.mkdir(parents=True, exist_ok=True)
    for entry in upload.iterdir():
        if entry.is_dir():
            shutil.copytree(entry, folder / entry.name, symlinks=True)
        else:
            shutil.copy2(entry, folder / entry.name, follow_symlinks=False)


def _aria_entries(folder: Path, name: str = ARIA_UPLOAD_NAME) -> dict[str, Path]:
    return {"vrs": folder / f"{name}.vrs", "mps": folder / f"mps_{name}_vrs"}


def _ingest_all(settings: Settings) -> list[IngestResult]:
    """What the flow does, without Prefect: every complete upload, one after another."""
    with Registry.from_settings(settings) as registry:
        uploads = discover_uploads(settings.inbox_dir, settings.path(STAGING))
        return [
            ingest_upload(u, settings, registry)
            for u in uploads
            if is_complete(u, settings.upload_quiet_s)
        ]


def _snapshot(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture
def task_inbox(data_settings: Settings) -> Path:
    folder = data_settings.inbox_dir / TASK
    folder.mkdir(parents=True)
    return folder


@pytest.fixture
def registry_of(data_settings: Settings):
    with Registry.from_settings(data_settings) as registry:
        yield registry


# --- raw store ----------------------------------------------------------------------------------


def test_upload_hash_ignores_the_upload_name_and_sees_every_byte(aria_upload: Path) -> None:
    before = hash_upload(_aria_entries(aria_upload))
    renamed = aria_upload.parent / "renamed"
    renamed.mkdir()
    os.rename(aria_upload / "recording.vrs", renamed / "take2.vrs")
    os.rename(aria_upload / "mps_recording_vrs", renamed / "mps_take2_vrs")
    assert hash_upload(_aria_entries(renamed, "take2")) == before
    with (renamed / "mps_take2_vrs" / "slam" / "summary.json").open("ab") as f:
        f.write(b" ")
    assert hash_upload(_aria_entries(renamed, "take2")) != before


def test_upload_hash_does_not_follow_links(tmp_path: Path) -> None:
    (tmp_path / "a").write_bytes(b"one")
    (tmp_path / "b").write_bytes(b"two")
    folder = tmp_path / "up"
    folder.mkdir()
    (folder / "link").symlink_to(tmp_path / "a")
    before = hash_upload({"frames": folder})
    (tmp_path / "a").write_bytes(b"changed")
    assert hash_upload({"frames": folder}) == before


def test_sanitised_names_are_safe_and_keep_distinct_names_apart() -> None:
    assert sanitise_name("take_01") == "take_01"
    weird = ["a b", "a_b", "../etc", "-rf", "x\ny", "ü" * 200, ""]
    safe = [sanitise_name(n) for n in weird]
    assert len(set(safe)) == len(weird)
    for name in safe:
        assert name and len(name) <= 90 and "/" not in name and not name.startswith(("-", "."))
        assert all(c.isascii() and (c.isalnum() or c in "._-") for c in name)


def _other_filesystem(tmp_path: Path) -> Path | None:
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK) and shm.stat().st_dev != tmp_path.stat().st_dev:
        return shm
    return None


def test_move_across_filesystems_copies_verifies_then_removes_the_source(
    aria_upload: Path, tmp_path: Path
) -> None:
    other = _other_filesystem(tmp_path)
    if other is None:
        pytest.skip("no second writable filesystem (/dev/shm) to move across")
    source = other / f"humanego-test-{os.getpid()}-{tmp_path.name}"
    shutil.copytree(aria_upload, source)
    try:
        expected = hash_upload({"x": source})
        dest = tmp_path / "moved"
        move_entry(source, dest)
        assert not source.exists()
        assert hash_upload({"x": dest}) == expected
        assert not list(tmp_path.glob(".partial-*"))
    finally:
        shutil.rmtree(source, ignore_errors=True)


def test_move_across_filesystems_recreates_a_fifo_without_opening_it(tmp_path: Path) -> None:
    other = _other_filesystem(tmp_path)
    if other is None:
        pytest.skip("no second writable filesystem (/dev/shm) to move across")
    source = other / f"humanego-fifo-{os.getpid()}-{tmp_path.name}"
    source.mkdir()
    os.mkfifo(source / "pipe")
    try:
        move_entry(source, tmp_path / "moved")
        assert (tmp_path / "moved" / "pipe").is_fifo() and not source.exists()
    finally:
        shutil.rmtree(source, ignore_errors=True)


def test_move_refuses_to_overwrite(tmp_path: Path) -> None:
    (tmp_path / "a").write_text("a")
    (tmp_path / "b").write_text("b")
    with pytest.raises(FileExistsError):
        move_entry(tmp_path / "a", tmp_path / "b")
    assert (tmp_path / "b").read_text() == "b"


# --- one valid upload ---------------------------------------------------------------------------


def test_valid_aria_upload_is_stored_under_its_sha256_and_registered(
    aria_upload: Path, task_inbox: Path, data_settings: Settings, registry_of: Registry
) -> None:
    _copy_into(aria_upload, task_inbox)
    expected_id = hash_upload(_aria_entries(aria_upload))
    [result] = _ingest_all(data_settings)
    assert (result.outcome, result.recording_id) == ("accepted", expected_id)
    row = registry_of.recording(expected_id)
    assert row is not None
    assert (row.task, row.status, row.kind, row.frames) == (TASK, "accepted", "aria", 8)
    assert row.duration_s == pytest.approx(0.35, abs=0.01)
    stored = Path(data_settings.data_dir) / "raw" / expected_id
    assert Path(row.raw_path) == stored / "recording.vrs"
    assert hash_upload(_aria_entries(stored)) == expected_id
    assert _snapshot(stored / "mps_recording_vrs") == _snapshot(aria_upload / "mps_recording_vrs")
    assert list(task_inbox.iterdir()) == []


def test_second_ingest_changes_nothing(
    aria_upload: Path, task_inbox: Path, data_settings: Settings, registry_of: Registry
) -> None:
    _copy_into(aria_upload, task_inbox)
    _ingest_all(data_settings)
    rows = [r.as_row() for r in registry_of.recordings()]
    tree = sorted(
        p.as_posix() for p in data_settings.local_root.rglob("*") if "prefect" not in p.parts
    )
    assert _ingest_all(data_settings) == []
    assert [r.as_row() for r in registry_of.recordings()] == rows
    assert tree == sorted(
        p.as_posix() for p in data_settings.local_root.rglob("*") if "prefect" not in p.parts
    )


def test_same_content_again_is_a_duplicate_left_in_the_inbox(
    aria_upload: Path, task_inbox: Path, data_settings: Settings, registry_of: Registry
) -> None:
    _copy_into(aria_upload, task_inbox)
    [first] = _ingest_all(data_settings)
    again = task_inbox.parent / TASK
    shutil.copy2(aria_upload / "recording.vrs", again / "again.vrs")
    shutil.copytree(aria_upload / "mps_recording_vrs", again / "mps_again_vrs")
    before = _snapshot(again)
    [second] = _ingest_all(data_settings)
    assert (second.outcome, second.recording_id) == ("duplicate", first.recording_id)
    assert _snapshot(again) == before  # nothing lost, nothing moved
    assert len(registry_of.recordings()) == 1
    assert registry_of.recordings()[0].original_name == ARIA_UPLOAD_NAME


def test_frames_upload_ingests_as_frames(
    frames_upload: Path, task_inbox: Path, data_settings: Settings, registry_of: Registry
) -> None:
    shutil.copytree(frames_upload, task_inbox / "synthetic_take")
    [result] = _ingest_all(data_settings)
    assert result.outcome == "accepted", result.error
    row = registry_of.recording(result.recording_id or "")
    assert row is not None and (row.kind, row.frames) == ("frames", 60)
    assert Path(row.raw_path).name == "synthetic_take" and Path(row.raw_path).is_dir()


def test_inbox_on_another_filesystem_is_copied_verified_and_emptied(
    aria_upload: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, data_settings: Settings
) -> None:
    other = _other_filesystem(tmp_path)
    if other is None:
        pytest.skip("no second writable filesystem (/dev/shm) for the inbox")
    inbox = other / f"humanego-inbox-{os.getpid()}-{tmp_path.name}"
    try:
        _copy_into(aria_upload, inbox / TASK)
        monkeypatch.setenv("HUMANEGO_INBOX", str(inbox))
        [result] = _ingest_all(Settings())
        assert result.outcome == "accepted"
        assert result.recording_id == hash_upload(_aria_entries(aria_upload))
        assert list((inbox / TASK).iterdir()) == []
    finally:
        shutil.rmtree(inbox, ignore_errors=True)


# --- completeness -------------------------------------------------------------------------------


def test_upload_waits_for_its_done_marker_or_the_quiet_period(
    aria_upload: Path, task_inbox: Path
) -> None:
    _copy_into(aria_upload, task_inbox)
    [upload] = discover_uploads(task_inbox.parent, task_inbox.parent.parent / STAGING)
    newest = max(p.lstat().st_mtime for p in task_inbox.rglob("*"))
    assert not is_complete(upload, quiet_s=60, now=newest + 30)
    assert is_complete(upload, quiet_s=60, now=newest + 61)
    (task_inbox / f"{ARIA_UPLOAD_NAME}.done").touch()
    assert is_complete(upload, quiet_s=60, now=newest + 1)


def test_incomplete_upload_stays_in_the_inbox(
    aria_upload: Path, task_inbox: Path, data_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HUMANEGO_UPLOAD_QUIET_S", "3600")
    _copy_into(aria_upload, task_inbox)
    assert _ingest_all(Settings()) == []
    assert (task_inbox / "recording.vrs").exists()
    (task_inbox / "recording.done").touch()
    [result] = _ingest_all(Settings())
    assert result.outcome == "accepted"
    assert not (task_inbox / "recording.done").exists()


# --- bad input ----------------------------------------------------------------------------------


def _place_broken(case: BadInput, upload: Path, task_inbox: Path, tmp_path: Path) -> Path:
    """Break a copy of the upload, keep a pristine copy of the broken bytes, put it in the inbox."""
    broken = broken_upload(upload, tmp_path / f"broken_{case.name}", case.mutate)
    if case.kind == "frames":
        shutil.copytree(broken, task_inbox / case.name, symlinks=True)
    else:
        _copy_into(broken, task_inbox)
    return broken


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c.name for c in BAD_INPUTS])
def test_bad_upload_is_quarantined_unchanged_with_its_reason(
    case: BadInput,
    request: pytest.FixtureRequest,
    task_inbox: Path,
    data_settings: Settings,
    registry_of: Registry,
    tmp_path: Path,
) -> None:
    upload = request.getfixturevalue(f"{case.kind}_upload")
    broken = _place_broken(case, upload, task_inbox, tmp_path)
    [result] = _ingest_all(data_settings)
    assert result.outcome == "rejected"
    assert result.error is not None and case.message in result.error
    assert "\n" not in result.error and "Traceback" not in result.error
    assert "ingesting" not in result.error  # names the file where the user put it
    [quarantined] = (data_settings.local_root / "quarantine").iterdir()
    content = _snapshot(quarantined)
    details = json.loads(content.pop("error.json"))
    prefix = f"{case.name}/" if case.kind == "frames" else ""
    assert content == {prefix + k: v for k, v in _snapshot(broken).items()}
    assert details["message"] == result.error
    assert {"file", "field", "expected", "time"} <= details.keys()
    row = registry_of.recording(result.recording_id or "")
    assert row is not None and (row.status, row.error) == ("rejected", result.error)
    assert Path(row.raw_path) == quarantined
    assert list(task_inbox.iterdir()) == []


def test_unknown_task_folder_is_rejected(
    aria_upload: Path, data_settings: Settings, registry_of: Registry
) -> None:
    _copy_into(aria_upload, data_settings.inbox_dir / "juggle_knives")
    [result] = _ingest_all(data_settings)
    assert result.outcome == "rejected"
    assert "unknown task 'juggle_knives'" in (result.error or "")
    assert registry_of.recordings()[0].task == "juggle_knives"


def test_stray_file_is_rejected_as_no_known_layout(
    task_inbox: Path, data_settings: Settings, registry_of: Registry
) -> None:
    (task_inbox / "notes.txt").write_text("the croissant was stale")
    [result] = _ingest_all(data_settings)
    assert result.outcome == "rejected"
    assert "notes.txt: upload: an Aria pair" in (result.error or "")
    [quarantined] = (data_settings.local_root / "quarantine").iterdir()
    assert (quarantined / "notes.txt").read_text() == "the croissant was stale"


def test_link_out_of_the_inbox_is_refused_and_not_followed(
    aria_upload: Path, task_inbox: Path, data_settings: Settings, tmp_path: Path
) -> None:
    secret = tmp_path / "secret.json"
    secret.write_text('{"private": true}')
    _copy_into(aria_upload, task_inbox)
    summary = task_inbox / "mps_recording_vrs" / "slam" / "summary.json"
    summary.unlink()
    summary.symlink_to(secret)
    [result] = _ingest_all(data_settings)
    assert result.outcome == "rejected"
    assert f"summary.json: symlink: a file inside the upload, not a link to {secret}" in (
        result.error or ""
    )
    assert secret.read_text() == '{"private": true}'
    [quarantined] = (data_settings.local_root / "quarantine").iterdir()
    moved = quarantined / "mps_recording_vrs" / "slam" / "summary.json"
    assert moved.is_symlink() and os.readlink(moved) == str(secret)


def test_top_level_link_out_of_the_inbox_is_refused(
    aria_upload: Path, task_inbox: Path, data_settings: Settings
) -> None:
    shutil.copytree(aria_upload / "mps_recording_vrs", task_inbox / "mps_recording_vrs")
    (task_inbox / "recording.vrs").symlink_to(aria_upload / "recording.vrs")
    [result] = _ingest_all(data_settings)
    assert result.outcome == "rejected" and "recording.vrs: symlink" in (result.error or "")
    assert (aria_upload / "recording.vrs").is_file()


def test_fifo_in_an_upload_is_refused_without_being_opened(
    aria_upload: Path, task_inbox: Path, data_settings: Settings
) -> None:
    _copy_into(aria_upload, task_inbox)
    os.mkfifo(task_inbox / "mps_recording_vrs" / "pipe")
    [result] = _ingest_all(data_settings)  # would block forever if the FIFO were read
    assert result.outcome == "rejected" and "pipe: file type: a regular file" in (
        result.error or ""
    )


# --- interrupted runs ---------------------------------------------------------------------------


def test_upload_half_moved_by_a_killed_run_is_finished_by_the_next(
    aria_upload: Path, task_inbox: Path, data_settings: Settings, registry_of: Registry
) -> None:
    _copy_into(aria_upload, task_inbox)
    staged = data_settings.path(STAGING) / TASK / ARIA_UPLOAD_NAME
    staged.mkdir(parents=True)
    os.rename(task_inbox / "recording.vrs", staged / "recording.vrs")  # killed after one move
    (staged / ".partial-0123-mps_recording_vrs").mkdir()  # and half-way through a copy
    [result] = _ingest_all(data_settings)
    assert result.outcome == "accepted"
    assert result.recording_id == hash_upload(_aria_entries(aria_upload))
    assert list((data_settings.local_root / STAGING / TASK).iterdir()) == []
    stored = Path(data_settings.data_dir) / "raw" / (result.recording_id or "")
    assert sorted(p.name for p in stored.iterdir()) == [
        "ingest.json",
        "mps_recording_vrs",
        "recording.vrs",
    ]


def test_stored_but_unregistered_upload_is_registered_on_rerun(
    aria_upload: Path, task_inbox: Path, data_settings: Settings, registry_of: Registry
) -> None:
    _copy_into(aria_upload, task_inbox)
    [result] = _ingest_all(data_settings)
    row = registry_of.recording(result.recording_id or "")
    assert row is not None
    with registry_of.transaction() as session:  # as if killed between rename and commit
        session.delete(session.get(type(row), row.id))
    assert reconcile(data_settings, registry_of) == 1
    again = registry_of.recording(row.id)
    assert again is not None
    assert (again.status, again.frames, again.raw_path) == ("accepted", 8, row.raw_path)


def test_held_claim_makes_another_ingest_skip_the_upload(
    aria_upload: Path, task_inbox: Path, data_settings: Settings, registry_of: Registry
) -> None:
    from tasks.ingest import claim

    _copy_into(aria_upload, task_inbox)
    [upload] = discover_uploads(data_settings.inbox_dir, data_settings.path(STAGING))
    with claim(data_settings.path(STAGING), upload) as staging:
        assert staging is not None
        result = ingest_upload(upload, data_settings, registry_of)
    assert (result.outcome, result.error) == ("skipped", "claimed by another ingest")
    assert ingest_upload(upload, data_settings, registry_of).outcome == "accepted"


# --- two processes ------------------------------------------------------------------------------

_WORKER = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from storage.registry import Registry
    from storage.settings import get_settings
    from tasks.ingest import STAGING, discover_uploads, ingest_upload

    Path(sys.argv[2]).touch()  # imported: ready to race
    start = Path(sys.argv[1])
    while not start.exists():
        time.sleep(0.005)
    settings = get_settings()
    with Registry.from_settings(settings) as registry:
        uploads = discover_uploads(settings.inbox_dir, settings.path(STAGING))
        results = [ingest_upload(u, settings, registry).model_dump() for u in uploads]
    print(json.dumps(results))
    """
)


@pytest.mark.parametrize(
    "backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def test_two_ingest_processes_register_each_upload_exactly_once(
    backend: str,
    request: pytest.FixtureRequest,
    aria_upload: Path,
    task_inbox: Path,
    data_settings: Settings,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    if backend == "postgres":
        monkeypatch.setenv("HUMANEGO_DATABASE_URL", request.getfixturevalue("postgres_url"))
    count = 5
    for i in range(count):  # distinct content: a trailing space more in one JSON file
        name = f"take{i}"
        shutil.copy2(aria_upload / "recording.vrs", task_inbox / f"{name}.vrs")
        shutil.copytree(aria_upload / "mps_recording_vrs", task_inbox / f"mps_{name}_vrs")
        with (task_inbox / f"mps_{name}_vrs" / "slam" / "summary.json").open("a") as f:
            f.write(" " * (i + 1))
    (task_inbox / "take0b.vrs").write_bytes((task_inbox / "take0.vrs").read_bytes())
    shutil.copytree(task_inbox / "mps_take0_vrs", task_inbox / "mps_take0b_vrs")  # a duplicate
    with Registry.from_settings(Settings()):  # migrated before the race, as `serve` does
        pass
    start = tmp_path / "go"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    workers = [
        subprocess.Popen(
            [sys.executable, "-c", _WORKER, str(start), str(tmp_path / f"ready{i}")],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    deadline = time.monotonic() + 60
    while not all((tmp_path / f"ready{i}").exists() for i in range(2)):
        assert time.monotonic() < deadline and all(w.poll() is None for w in workers)
        time.sleep(0.01)
    start.touch()
    outputs = [w.communicate(timeout=120) for w in workers]
    assert all(w.returncode == 0 for w in workers), [err for _, err in outputs]
    results = [r for out, _ in outputs for r in json.loads(out)]
    accepted = [r["name"] for r in results if r["outcome"] == "accepted"]
    assert sorted(accepted) == sorted({*accepted}) and len(accepted) == count
    with Registry.from_settings(Settings()) as registry:
        rows = registry.recordings()
    assert len(rows) == count and all(r.status == "accepted" for r in rows)
    assert len(list((Path(data_settings.data_dir) / "raw").iterdir())) == count
    # One copy of the duplicated content stays in the inbox: the one processed second.
    left = sorted(p.name for p in task_inbox.iterdir())
    assert left in (["mps_take0_vrs", "take0.vrs"], ["mps_take0b_vrs", "take0b.vrs"])
    duplicates = {r["name"] for r in results if r["outcome"] == "duplicate"}
    assert [f"{name}.vrs" for name in duplicates] == left[1:]


# --- flow and command line ----------------------------------------------------------------------


def test_ingest_flow_returns_a_summary(
    prefect_harness: None,
    aria_upload: Path,
    task_inbox: Path,
    data_settings: Settings,
    tmp_path: Path,
) -> None:
    from flows.ingest import ingest

    _copy_into(aria_upload, task_inbox)
    (task_inbox / "stray.txt").write_text("not a recording")
    summary = ingest(str(data_settings.inbox_dir))
    assert (summary.accepted, summary.rejected, summary.duplicates) == (1, 1, 0)


def test_cli_ingests_then_changes_nothing_and_lists_json(
    prefect_harness: None, aria_upload: Path, task_inbox: Path, data_settings: Settings
) -> None:
    _copy_into(aria_upload, task_inbox)
    runner = CliRunner()
    first = runner.invoke(app, ["ingest"])
    assert first.exit_code == 0, first.output
    assert "accepted 1, rejected 0" in first.stdout
    second = runner.invoke(app, ["ingest"])
    assert second.exit_code == 0 and "accepted 0, rejected 0, duplicates 0" in second.stdout
    listed = runner.invoke(app, ["recordings", "--json"])
    assert listed.exit_code == 0
    [row] = json.loads(listed.stdout)
    assert row["id"] == hash_upload(_aria_entries(aria_upload))
    assert (row["task"], row["status"], row["frames"]) == (TASK, "accepted", 8)
    assert row["duration_s"] == pytest.approx(0.35, abs=0.01) and row["error"] is None


def test_cli_reports_a_rejection_as_one_error_line(
    prefect_harness: None, aria_upload: Path, task_inbox: Path, data_settings: Settings
) -> None:
    _copy_into(aria_upload, task_inbox)
    (task_inbox / "mps_recording_vrs" / "hand_tracking" / "hand_tracking_results.csv").unlink()
    result = CliRunner().invoke(app, ["ingest"])
    assert result.exit_code == 1
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "hand_tracking_results.csv: file: present" in errors[0]
    assert "Traceback" not in result.output
    listed = json.loads(CliRunner().invoke(app, ["recordings", "--json"]).stdout)
    assert [(r["status"], r["error"] in errors[0]) for r in listed] == [("rejected", True)]


@pytest.mark.slow
def test_two_humanego_ingest_commands_at_once_register_each_upload_once(
    aria_upload: Path, task_inbox: Path, data_settings: Settings
) -> None:
    """Two CLI runs, each with its own temporary Prefect server on one PREFECT_HOME."""
    for i in range(3):
        shutil.copy2(aria_upload / "recording.vrs", task_inbox / f"take{i}.vrs")
        shutil.copytree(aria_upload / "mps_recording_vrs", task_inbox / f"mps_take{i}_vrs")
        with (task_inbox / f"mps_take{i}_vrs" / "slam" / "summary.json").open("a") as f:
            f.write(" " * (i + 1))
    humanego = Path(sys.executable).parent / "humanego"
    runs = [
        subprocess.Popen([humanego, "ingest"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for _ in range(2)
    ]
    outputs = [run.communicate(timeout=540) for run in runs]
    assert [run.returncode for run in runs] == [0, 0], [err[-2000:] for _, err in outputs]
    with Registry.from_settings(data_settings) as registry:
        assert len(registry.recordings(status="accepted")) == 3
    assert list(task_inbox.iterdir()) == []


def test_cli_refuses_an_inbox_that_does_not_exist(data_settings: Settings, tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["ingest", "--inbox", str(tmp_path / "typo")])
    assert result.exit_code == 1
    assert (
        result.stderr.strip()
        == f"error: --inbox {tmp_path / 'typo'}: an existing folder of <task>/ upload folders"
    )
