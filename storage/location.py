"""Where a shared store lives: a local folder, or a folder of an fsspec URL (DESIGN.md 5).

The shared stores (raw/, artefacts/, datasets/) hold only immutable, content-addressed folders
(`raw/<sha256>`, `artefacts/<stage>/<key>`, `datasets/<id>`), so one small interface covers
them: write a folder locally, `publish` it whole, `fetch` a local copy to read. A local folder
publishes by one atomic rename, as it always has. An object store (`s3://bucket/prefix`) has no
rename: publishing uploads every file and then a `.complete` marker, the one object whose
presence says the folder is whole; readers that need local files (projectaria_tools, OpenCV)
read a copy in the cache folder, downloaded once on a miss and never stale.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

from schemas.errors import NotFoundError, StorageError

if TYPE_CHECKING:  # fsspec and Prefect load only for a URL data dir: a plain path stays lean
    from fsspec import AbstractFileSystem
    from prefect.filesystems import RemoteFileSystem

COMPLETE = ".complete"  # an object store's folder is whole once this object exists
_URL = re.compile(r"^(?P<protocol>[A-Za-z][A-Za-z0-9+.-]*)://(?P<rest>.*)$")
# A write refused with one of these is the disk's fault, not the code's: the user frees space,
# remounts or fixes the folder's owner, and runs again.
_DISK_FAULTS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES})


def is_url(data_dir: str) -> bool:
    return _URL.match(data_dir) is not None


def check_data_dir(value: str) -> str:
    """A plain path as it is, `file://` as its path, another URL if fsspec can open it.

    Raises ValueError with the reason (pydantic turns it into the HUMANEGO_DATA_DIR line).
    """
    match = _URL.match(value)
    if match is None:
        return value
    import fsspec

    protocol, rest = match["protocol"].lower(), match["rest"]
    if protocol in ("file", "local"):
        return rest
    try:
        fsspec.get_filesystem_class(protocol)
    except ValueError:
        raise ValueError(
            f"{value}: unknown storage protocol {protocol!r} "
            "(a folder, or an fsspec URL such as s3://bucket/prefix)"
        ) from None
    except ImportError as error:
        raise ValueError(f"{value}: {protocol}:// needs a package: {error}") from None
    if not rest.strip("/"):
        raise ValueError(f"{value}: no bucket or folder after {protocol}://")
    return value.rstrip("/")


@contextmanager
def disk_faults(what: str, then: str = "") -> Iterator[None]:
    """A write the disk refuses (full, over quota, read-only, not ours) becomes one StorageError
    line naming `what` was written; any other OSError is a bug and keeps its traceback."""
    try:
        yield
    except OSError as error:
        if error.errno not in _DISK_FAULTS:
            raise
        reason = os.strerror(error.errno).lower()
        raise StorageError(f"{what}: {reason}" + (f"; {then}" if then else "")) from error


def absolute(data_dir: str) -> str:
    """The data dir as a child process in another working directory must see it."""
    return data_dir if is_url(data_dir) else str(Path(data_dir).resolve())


def _adopt(tmp: Path, final: Path) -> bool:
    """Rename a finished folder into place; False (tmp untouched) when one is there already."""
    final.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(tmp, final)  # refuses a non-empty target: the first writer wins
    except OSError as error:
        if error.errno in (errno.ENOTEMPTY, errno.EEXIST) and final.is_dir():
            return False
        raise
    return True


def _new_folder(final: Path, what: str) -> Path:
    """The first write of every artefact, dataset and cached copy: a read-only mount or a full
    disk says so here, in one line naming the folder."""
    with disk_faults(f"{what} {final.parent}"):
        final.parent.mkdir(parents=True, exist_ok=True)
        return Path(
            tempfile.mkdtemp(prefix=f".{final.name[:16]}.", suffix=".tmp", dir=final.parent)
        )


@dataclass(frozen=True)
class LocalFolder:
    """A store in a local (or mounted) folder: atomic renames, reads in place."""

    root: Path

    def url(self, *parts: str) -> str:
        return str(self.root.joinpath(*parts).resolve())

    def new_folder(self, *parts: str) -> Path:
        """An empty hidden folder beside `parts` (same filesystem: `publish` renames it)."""
        return _new_folder(self.root.joinpath(*parts), "data dir")

    def publish(self, folder: Path, *parts: str) -> bool:
        """Make `folder` appear whole at `parts`; False (folder untouched) if one is there."""
        return _adopt(folder, self.root.joinpath(*parts))

    def complete(self, *parts: str) -> bool:
        return self.root.joinpath(*parts).is_dir()

    def exists(self, *parts: str) -> bool:
        return self.root.joinpath(*parts).is_file()

    def read_text(self, *parts: str) -> str:
        return self.root.joinpath(*parts).read_text()

    def folders(self) -> list[str]:
        """Names of the folders in the store (hidden temporary folders aside)."""
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and p.name[0] != ".")

    def fetch(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    def local_path(self, url: str) -> Path:
        """A recorded path, read in place."""
        return Path(url)

    def result_storage(self) -> Path:
        """Where Prefect keeps its result records (beside the artefacts they name)."""
        return self.root


@dataclass(frozen=True)
class RemoteFolder:
    """A store under an fsspec URL, read through a local cache folder."""

    base_url: str  # e.g. s3://bucket/prefix/raw
    fs: AbstractFileSystem
    root: str  # base_url without its protocol, as `fs` names paths
    cache: Path  # local copies of published folders, and folders being written

    @classmethod
    def open(cls, url: str, cache: Path) -> RemoteFolder:
        import fsspec

        # No listings cache: other machines add folders, and a stale listing would hide them.
        fs, root = fsspec.core.url_to_fs(url, use_listings_cache=False)
        return cls(base_url=url, fs=fs, root=root.rstrip("/"), cache=cache)

    def _path(self, *parts: str) -> str:
        return "/".join([self.root, *parts])

    def url(self, *parts: str) -> str:
        return "/".join([self.base_url, *parts])

    def new_folder(self, *parts: str) -> Path:
        """An empty hidden folder in the cache; `publish` uploads it and keeps it as the copy."""
        return _new_folder(self.cache.joinpath(*parts), "cache dir")

    def publish(self, folder: Path, *parts: str) -> bool:
        """Upload every file of `folder`, then the marker; False (folder untouched) if whole there.

        The local folder then becomes the cached copy (or is removed if it is on another disk).
        Two machines publishing the same content-addressed folder write the same bytes.
        """
        if self.complete(*parts):
            return False
        files = sorted(p for p in folder.rglob("*") if p.is_file())
        remote = self._path(*parts)
        self.fs.put(
            [str(p) for p in files], [f"{remote}/{p.relative_to(folder).as_posix()}" for p in files]
        )
        self.fs.pipe_file(f"{remote}/{COMPLETE}", b"")
        try:
            if not _adopt(folder, self.cache.joinpath(*parts)):
                shutil.rmtree(folder)
        except OSError as error:
            if error.errno != errno.EXDEV:
                raise
            shutil.rmtree(folder)
        return True

    def complete(self, *parts: str) -> bool:
        return self.fs.exists(self._path(*parts, COMPLETE))

    def exists(self, *parts: str) -> bool:
        return self.fs.isfile(self._path(*parts))

    def read_text(self, *parts: str) -> str:
        return self.fs.cat_file(self._path(*parts)).decode()

    def folders(self) -> list[str]:
        try:
            entries = self.fs.ls(self.root, detail=True)
        except FileNotFoundError:
            return []
        names = (
            e["name"].rstrip("/").rsplit("/", 1)[-1] for e in entries if e["type"] == "directory"
        )
        return sorted(n for n in names if not n.startswith("."))

    def fetch(self, *parts: str) -> Path:
        """The cached local copy of a published folder, downloaded on a miss."""
        final = self.cache.joinpath(*parts)
        if final.is_dir():
            return final
        if not self.complete(*parts):
            raise NotFoundError(f"{self.url(*parts)}: not in the store (no {COMPLETE} marker)")
        remote = self._path(*parts)
        sources = [p for p in self.fs.find(remote) if p.rsplit("/", 1)[-1] != COMPLETE]
        tmp = self.new_folder(*parts)
        try:
            targets = [tmp / p[len(remote) + 1 :] for p in sources]
            for target in targets:
                target.parent.mkdir(parents=True, exist_ok=True)
            self.fs.get(sources, [str(t) for t in targets])
            if not _adopt(tmp, final):  # another reader on this machine was quicker
                shutil.rmtree(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return final

    def local_path(self, url: str) -> Path:
        """The local copy of a file or folder inside one of this store's published folders."""
        path = self.fs._strip_protocol(url).rstrip("/")
        if not path.startswith(self.root + "/"):
            raise NotFoundError(f"{url}: not inside the store {self.base_url}")
        top, _, rest = path[len(self.root) + 1 :].partition("/")
        local = self.fetch(top)
        return local / rest if rest else local

    @cached_property
    def _result_block(self) -> RemoteFileSystem:
        from prefect.filesystems import RemoteFileSystem

        block = RemoteFileSystem(basepath=self.base_url)
        digest = hashlib.sha256(self.base_url.encode()).hexdigest()[:16]
        block.save(f"humanego-{digest}", overwrite=True, _sync=True)
        return block

    def result_storage(self) -> RemoteFileSystem:
        """A Prefect file-system block on the same URL (Prefect reads and writes it by fsspec).

        Prefect takes only a block saved on its server; every worker then loads it from there.
        """
        return self._result_block


Location = LocalFolder | RemoteFolder


def store_location(data_dir: str, name: str, cache_dir: Path) -> Location:
    """The store `name` (raw, artefacts, datasets) of a data dir that `check_data_dir` accepted."""
    if not is_url(data_dir):
        folder = Path(data_dir) / name
        with disk_faults(f"data dir {data_dir}"):
            folder.mkdir(parents=True, exist_ok=True)
        return LocalFolder(folder)
    # One cache per data dir: two buckets may hold different bytes under one key.
    digest = hashlib.sha256(data_dir.encode()).hexdigest()[:16]
    return RemoteFolder.open(f"{data_dir}/{name}", cache_dir / digest / name)
