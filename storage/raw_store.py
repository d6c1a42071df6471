"""The raw store and quarantine: streamed content hashes and moves that never change a byte.

An upload is a few top-level entries (an Aria `<name>.vrs` beside `mps_<name>_vrs/`, or one
frames folder), each given a role name so that its hash does not depend on the upload's name:
the same content uploaded twice under two names has one id (DESIGN.md 7).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import stat
import uuid
from collections.abc import Iterator, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

CHUNK_BYTES = 1 << 20  # hash and copy in 1 MiB pieces: memory stays flat for any upload size
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def sanitise_name(name: str, max_len: int = 80) -> str:
    """A name safe as one path component; a changed name gets a short digest of the original."""
    safe = _UNSAFE.sub("_", name).strip("._-")[:max_len] or "upload"
    if safe == name:
        return safe
    return f"{safe}-{hashlib.sha256(name.encode()).hexdigest()[:8]}"


def _files(root: Path) -> Iterator[tuple[str, Path]]:
    """(posix path relative to root, path) of every file and link under root; links not followed."""
    if root.is_symlink() or not root.is_dir():
        yield "", root
        return
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        linked_dirs = [d for d in dirnames if (here / d).is_symlink()]
        dirnames[:] = [d for d in dirnames if d not in linked_dirs]
        for name in [*filenames, *linked_dirs]:
            yield (here / name).relative_to(root).as_posix(), here / name


def upload_files(entries: Mapping[str, Path]) -> list[tuple[str, Path]]:
    """Every file of an upload as (role/relative path, path), sorted: the order the hash reads."""
    files = []
    for role, root in entries.items():
        for rel, path in _files(root):
            files.append((f"{role}/{rel}" if rel else role, path))
    return sorted(files)


def hash_upload(entries: Mapping[str, Path]) -> str:
    """sha256 over the sorted (role/relative path, size, bytes) of every file, streamed.

    A symlink contributes its target text, never the target's bytes: hashing follows no link.
    Ingest refuses links out of the upload and special files after hashing (`check_entries`).
    """
    digest = hashlib.sha256()
    for rel, path in upload_files(entries):
        digest.update(rel.encode() + b"\0")
        if path.is_symlink():
            digest.update(b"link\0" + os.readlink(path).encode() + b"\0")
            continue
        if not path.is_file():  # a FIFO or device: never opened (it could block or never end)
            digest.update(b"special\0" + oct(path.lstat().st_mode).encode() + b"\0")
            continue
        digest.update(path.stat().st_size.to_bytes(8, "little"))
        with path.open("rb") as f:
            while chunk := f.read(CHUNK_BYTES):
                digest.update(chunk)
    return digest.hexdigest()


def move_entry(src: Path, dest: Path) -> None:
    """Move a file or folder to `dest` (which must not exist) so that it appears there whole.

    A rename when both sit on one filesystem; otherwise copy beside `dest`, verify the copy's
    hash against the source, rename it into place, and only then remove the source.
    """
    if dest.exists() or dest.is_symlink():
        raise FileExistsError(errno.EEXIST, "move target exists", str(dest))
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(src, dest)
        return
    except OSError as error:
        if error.errno != errno.EXDEV:
            raise
    partial = dest.parent / f".partial-{uuid.uuid4().hex}-{dest.name}"
    try:
        if src.is_dir() and not src.is_symlink():
            shutil.copytree(src, partial, symlinks=True, copy_function=_copy_file)
        else:
            _copy_file(src, partial)
        if hash_upload({"x": partial}) != hash_upload({"x": src}):
            raise OSError(errno.EIO, "copy differs from its source", str(src))
        os.rename(partial, dest)
    finally:
        _remove(partial)
    _remove(src)


def remove_partials(folder: Path) -> None:
    """Delete the half-made copies a killed `move_entry` left in `folder` (sources remain)."""
    for partial in folder.glob(".partial-*"):
        _remove(partial)


def _copy_file(src: str | Path, dest: str | Path) -> None:
    if Path(src).is_symlink():
        os.symlink(os.readlink(src), dest)
        return
    if stat.S_ISFIFO(os.lstat(src).st_mode):  # opening one would block: make a new one
        os.mkfifo(dest)
        return
    with open(src, "rb") as fin, open(dest, "wb") as fout:
        shutil.copyfileobj(fin, fout, CHUNK_BYTES)
        fout.flush()
        os.fsync(fout.fileno())
    shutil.copystat(src, dest)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def quarantine(staging: Path, quarantine_root: Path, name: str, error: dict[str, Any]) -> Path:
    """Write `error.json` into the staging folder and rename it to `quarantine/<UTC>-<name>/`."""
    now = datetime.now(UTC)
    write_json_atomic(staging / "error.json", {**error, "time": now.isoformat()})
    quarantine_root.mkdir(parents=True, exist_ok=True)
    stamp = now.strftime("%Y%m%dT%H%M%S.%fZ")
    target = quarantine_root / f"{stamp}-{sanitise_name(name)}"
    os.rename(staging, target)
    return target


def write_json_atomic(path: Path, payload: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}")
    tmp.write_text(json.dumps(payload, indent=2, default=str) + "\n")
    os.replace(tmp, path)
