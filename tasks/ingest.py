"""Inbox ingest: complete uploads in `inbox/<task>/` become raw-store recordings or quarantined
rejections, each registered once (DESIGN.md 4.1, 7; issue 2).

Per upload, under an exclusive claim: hash -> known? -> gather into a staging folder ->
validate -> publish to `raw/<sha256>/` (a rename, or an upload to an object-store data dir;
storage/location.py) or rename to `quarantine/<time>-<name>/` -> register.

Claims: a `flock` on `ingesting/<task>/<name>.lock`. Any number of threads or processes may
scan the same inbox; only the holder of an upload's lock touches it, and a lock dies with its
process, so an upload left in `ingesting/` by a killed run is picked up by the next one.
A recording already accepted under its content hash is a duplicate: it is left in the inbox
untouched (no byte is lost, nothing is registered twice) and reported until someone removes it.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel

from schemas.errors import InvalidRecordingError, UnknownTaskError
from schemas.task_specs import TASK_FILE
from storage.location import disk_faults
from storage.raw_store import (
    hash_upload,
    move_entry,
    quarantine,
    remove_partials,
    sanitise_name,
    write_json_atomic,
)
from storage.registry import RecordingRow, Registry
from storage.registry.models import utc_now
from storage.settings import Settings

UploadKind = Literal["aria", "frames", "unknown"]
Outcome = Literal["accepted", "rejected", "duplicate", "skipped"]
_MPS_DIR = re.compile(r"^mps_(?P<name>.+)_vrs$")
STAGING = "ingesting"
INGEST_JSON = "ingest.json"  # beside the upload in raw/<id>/: lets a rerun register it


@dataclass(frozen=True)
class Upload:
    """One upload: an Aria pair named `name`, a frames folder `name`, or a stray file."""

    task: str
    name: str
    kind: UploadKind
    folder: Path  # the inbox task folder it arrived in

    @property
    def key(self) -> str:
        """The sanitised name: its claim, staging and quarantine folder names."""
        return sanitise_name(self.name)

    @property
    def entry_names(self) -> dict[str, str]:
        """Hash role -> file or folder name of each top-level entry."""
        if self.kind == "aria":
            return {"vrs": f"{self.name}.vrs", "mps": f"mps_{self.name}_vrs"}
        return {self.kind: self.name}

    @property
    def marker(self) -> Path:
        return self.folder / f"{self.name}.done"


class IngestResult(BaseModel):
    task: str
    name: str
    outcome: Outcome
    recording_id: str | None = None
    path: str | None = None  # raw path, quarantine folder, or the duplicate left in the inbox
    error: str | None = None


class IngestSummary(BaseModel):
    accepted: int = 0
    rejected: int = 0
    duplicates: int = 0
    skipped: int = 0  # claimed by another ingest, or not complete yet
    results: list[IngestResult] = []

    @classmethod
    def of(cls, results: list[IngestResult], waiting: int = 0) -> IngestSummary:
        count = {o: sum(r.outcome == o for r in results) for o in ("accepted", "rejected")}
        return cls(
            accepted=count["accepted"],
            rejected=count["rejected"],
            duplicates=sum(r.outcome == "duplicate" for r in results),
            skipped=sum(r.outcome == "skipped" for r in results) + waiting,
            results=results,
        )


# --- discovery --------------------------------------------------------------------------------


def uploads_in(folder: Path, task: str, home: Path | None = None) -> list[Upload]:
    """The uploads among one folder's entries (hidden files, `.done` markers and the task's
    declaration `task.toml` aside)."""
    found: dict[str, Upload] = {}
    for entry in sorted(folder.iterdir()):
        name = entry.name
        if name.startswith(".") or name.endswith(".done") or name == TASK_FILE:
            continue
        is_dir = entry.is_dir() and not entry.is_symlink()
        if name.endswith(".vrs") and not is_dir:
            upload = Upload(task, name[: -len(".vrs")], "aria", home or folder)
        elif is_dir and (match := _MPS_DIR.match(name)):
            upload = Upload(task, match["name"], "aria", home or folder)
        else:
            upload = Upload(task, name, "frames" if is_dir else "unknown", home or folder)
        found.setdefault(f"{upload.kind}:{upload.name}", upload)
    return list(found.values())


def discover_uploads(inbox: Path, staging_root: Path) -> list[Upload]:
    """Uploads in `inbox/<task>/`, plus those a killed run left in `ingesting/<task>/`."""

    def folders(root: Path) -> list[Path]:
        return sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []

    uploads: dict[tuple[str, str, str], Upload] = {}
    for task_dir in folders(inbox):
        for upload in uploads_in(task_dir, task_dir.name):
            uploads[(upload.task, upload.kind, upload.name)] = upload
    for staged in folders(staging_root):
        for stage in folders(staged):
            for upload in uploads_in(stage, staged.name, home=inbox / staged.name):
                uploads.setdefault((upload.task, upload.kind, upload.name), upload)
    return list(uploads.values())


def is_complete(upload: Upload, quiet_s: float, now: float | None = None) -> bool:
    """A `<name>.done` marker exists, or nothing in the upload changed for `quiet_s` seconds."""
    if upload.marker.exists():
        return True
    now = time.time() if now is None else now
    latest = 0.0
    for name in upload.entry_names.values():
        for path in _tree(upload.folder / name):
            latest = max(latest, path.lstat().st_mtime)
    return now - latest >= quiet_s


def _tree(root: Path) -> Iterator[Path]:
    if not (root.exists() or root.is_symlink()):
        return
    yield root
    if root.is_dir() and not root.is_symlink():
        for dirpath, dirnames, filenames in os.walk(root):
            for name in [*dirnames, *filenames]:
                yield Path(dirpath) / name


# --- checks -----------------------------------------------------------------------------------


def check_entries(entries: dict[str, Path]) -> None:
    """Refuse links that lead out of their own upload (so also out of the inbox), and FIFOs,
    sockets or devices: only regular files, folders and links inside the upload are read."""
    for root in entries.values():
        inside = root.resolve() if root.is_dir() and not root.is_symlink() else None
        for path in _tree(root):
            if path.is_symlink():
                target = (path.parent / os.readlink(path)).resolve()
                if inside is None or not target.is_relative_to(inside):
                    raise InvalidRecordingError(
                        path, "symlink", f"a file inside the upload, not a link to {target}"
                    )
            elif not (path.is_file() or path.is_dir()):
                raise InvalidRecordingError(path, "file type", "a regular file or folder")


def check_kind(upload: Upload, staging: Path) -> Path:
    """The path the validator reads: an Aria pair's `.vrs` (else its MPS folder), or the folder."""
    if upload.kind == "unknown":
        raise InvalidRecordingError(
            staging / upload.name,
            "upload",
            "an Aria pair (<name>.vrs beside mps_<name>_vrs/) or a frames-recording folder",
        )
    present = [staging / n for n in upload.entry_names.values() if (staging / n).exists()]
    return present[0]  # an Aria pair without its .vrs goes by its MPS folder


# --- claims and moves -------------------------------------------------------------------------


@contextmanager
def claim(staging_root: Path, upload: Upload) -> Iterator[Path | None]:
    """Hold the upload's lock and yield its staging folder, or None if another ingest holds it."""
    folder = staging_root / upload.task
    lock_path = folder / f"{upload.key}.lock"
    with disk_faults(f"data dir {staging_root}"):  # an ingest's first write: say a read-only one
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock_path, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield None
            return
        if os.fstat(fd).st_ino != _inode(lock_path):  # the previous holder removed this file
            yield None
            return
        staging = folder / upload.key
        staging.mkdir(exist_ok=True)
        remove_partials(staging)
        try:
            yield staging
        finally:
            if staging.is_dir() and not any(staging.iterdir()):
                staging.rmdir()
            lock_path.unlink(missing_ok=True)
    finally:
        os.close(fd)


def _inode(path: Path) -> int | None:
    try:
        return path.stat().st_ino
    except FileNotFoundError:
        return None


def locate(upload: Upload, staging: Path) -> dict[str, Path]:
    """Hash role -> where each entry is now: the staging folder, else the inbox."""
    entries = {}
    for role, name in upload.entry_names.items():
        for place in (staging / name, upload.folder / name):
            if place.exists() or place.is_symlink():
                entries[role] = place
                break
    return entries


def _gather(entries: dict[str, Path], staging: Path) -> None:
    for path in entries.values():
        if path.parent != staging:
            move_entry(path, staging / path.name)


def _give_back(upload: Upload, staging: Path) -> None:
    """Return staged entries to the inbox (a duplicate found after a killed run)."""
    for name in upload.entry_names.values():
        if (staging / name).exists() or (staging / name).is_symlink():
            move_entry(staging / name, upload.folder / name)


# --- one upload -------------------------------------------------------------------------------


def ingest_upload(upload: Upload, settings: Settings, registry: Registry) -> IngestResult:
    """Hash, validate, store and register one complete upload; never raises for bad input."""
    result = IngestResult(task=upload.task, name=upload.name, outcome="skipped")
    with claim(settings.path(STAGING), upload) as staging:
        if staging is None:
            return result.model_copy(update={"error": "claimed by another ingest"})
        entries = locate(upload, staging)
        if not entries:  # another ingest finished it between our scan and our claim
            return result
        recording_id = hash_upload(entries)
        known = registry.recording(recording_id)
        if known is not None and known.status == "accepted":
            _give_back(upload, staging)
            return result.model_copy(
                update={
                    "outcome": "duplicate",
                    "recording_id": recording_id,
                    "path": str(upload.folder / next(iter(upload.entry_names.values()))),
                }
            )
        # The readers (projectaria_tools, PyAV, SciPy) load only when there is an upload to
        # validate: an ingest of an empty inbox then starts in a fraction of the time.
        from tasks.recordings.validate import validate_recording

        try:
            check_entries(entries)  # before any move: links resolve where they arrived
            _gather(entries, staging)
            upload.marker.unlink(missing_ok=True)
            summary = validate_recording(check_kind(upload, staging), upload.task)
        except (InvalidRecordingError, UnknownTaskError) as error:
            _gather(locate(upload, staging), staging)
            return _reject(upload, staging, recording_id, error, settings, registry)
        raw = settings.store("raw")
        row = RecordingRow(
            id=recording_id,
            task=upload.task,
            status="accepted",
            kind=summary.kind,
            device=summary.device,
            frames=summary.num_frames,
            duration_s=summary.duration_s,
            error=None,
            original_name=upload.name,
            raw_path=raw.url(recording_id, check_kind(upload, staging).name),
            created_at=utc_now(),
        )
        write_json_atomic(staging / INGEST_JSON, row.as_row())
        if not raw.publish(staging, recording_id):  # the first writer of an id wins
            (staging / INGEST_JSON).unlink()
            _give_back(upload, staging)  # the same content won a race under another name
            return result.model_copy(update={"outcome": "duplicate", "recording_id": recording_id})
        registry.save_recording(row)
        return result.model_copy(
            update={"outcome": "accepted", "recording_id": recording_id, "path": row.raw_path}
        )


def _reject(
    upload: Upload,
    staging: Path,
    recording_id: str,
    error: InvalidRecordingError | UnknownTaskError,
    settings: Settings,
    registry: Registry,
) -> IngestResult:
    """Quarantine the upload unchanged with an error.json, and register why."""
    # Name files where the user put them, not in our staging folder.
    message = str(error).replace(str(staging), str(upload.folder))
    details = {
        "id": recording_id,
        "task": upload.task,
        "original_name": upload.name,
        "file": getattr(error, "file", str(upload.folder)).replace(
            str(staging), str(upload.folder)
        ),
        "field": getattr(error, "field", "task"),
        "expected": getattr(error, "expected", message),
        "message": message,
    }
    target = quarantine(staging, settings.path("quarantine"), upload.key, details)
    registry.save_recording(
        RecordingRow(
            id=recording_id,
            task=upload.task,
            status="rejected",
            kind=None if upload.kind == "unknown" else upload.kind,
            device=None,
            frames=None,
            duration_s=None,
            error=message,
            original_name=upload.name,
            raw_path=str(target),
            created_at=utc_now(),
        )
    )
    return IngestResult(
        task=upload.task,
        name=upload.name,
        outcome="rejected",
        recording_id=recording_id,
        path=str(target),
        error=message,
    )


def reconcile(settings: Settings, registry: Registry) -> int:
    """Register stored or quarantined uploads that a killed run moved but did not register."""
    known = registry.recording_ids()
    raw = settings.store("raw")
    columns = [c.key for c in RecordingRow.__table__.columns if c.key != "created_at"]
    rows = [  # a raw folder is named by its id: one listing, and only unknown ones are read
        RecordingRow(
            **{
                k: v
                for k, v in json.loads(raw.read_text(name, INGEST_JSON)).items()
                if k in columns
            }
        )
        for name in raw.folders()
        if name not in known and raw.complete(name) and raw.exists(name, INGEST_JSON)
    ]
    for folder in settings.path("quarantine").iterdir():
        if not (folder / "error.json").is_file():
            continue
        details = json.loads((folder / "error.json").read_text())
        rows.append(
            RecordingRow(
                id=details["id"],
                task=details["task"],
                status="rejected",
                error=details["message"],
                original_name=details["original_name"],
                raw_path=str(folder),
            )
        )
    added = 0
    for row in rows:
        if row.id in known:
            continue
        registry.save_recording(row)
        known.add(row.id)
        added += 1
    return added
