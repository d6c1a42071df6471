"""The inbox watcher (DESIGN.md 5): Prefect has no file sensor, so watchdog wakes a rescan.

Filesystem events only shorten the wait; every `rescan_s` the inbox is scanned anyway, so a
missed event (network mounts, inotify limits) delays an upload, never loses it. Completeness
is the ingest's own rule (`tasks.ingest.is_complete`): one place decides when an upload is done.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

from watchdog.events import FileSystemEvent, FileSystemEventHandler
from watchdog.observers import Observer

from storage.datasets import registered_datasets
from storage.registry import Registry
from tasks.ingest import Upload, discover_uploads, is_complete

log = logging.getLogger(__name__)
UploadId = tuple[str, str, str]  # task, kind, name
DEBOUNCE_S = 1.0  # let a burst of events (a folder being copied) settle before scanning


class _Wake(FileSystemEventHandler):
    def __init__(self, event: threading.Event) -> None:
        self.event = event

    def on_any_event(self, event: FileSystemEvent) -> None:
        self.event.set()


class InboxWatcher:
    """Calls `start_ingest` once per batch of newly complete uploads."""

    def __init__(
        self,
        inbox: Path,
        staging: Path,
        start_ingest: Callable[[list[Upload]], None],
        quiet_s: float,
        rescan_s: float,
        retrigger_s: float,
    ) -> None:
        self.inbox, self.staging = inbox, staging
        self.start_ingest = start_ingest
        self.quiet_s, self.rescan_s, self.retrigger_s = quiet_s, rescan_s, retrigger_s
        self._started: dict[UploadId, float] = {}  # upload -> when its ingest was started
        self._wake = threading.Event()

    def scan(self, now: float | None = None) -> list[Upload]:
        """Complete uploads whose ingest was not started (or started `retrigger_s` ago)."""
        now = time.time() if now is None else now
        uploads = discover_uploads(self.inbox, self.staging)
        present = {(u.task, u.kind, u.name) for u in uploads}
        self._started = {k: t for k, t in self._started.items() if k in present}
        ready = [
            u
            for u in uploads
            if now - self._started.get((u.task, u.kind, u.name), -self.retrigger_s)
            >= self.retrigger_s
            and is_complete(u, self.quiet_s, now)
        ]
        if ready:
            self.start_ingest(ready)
            self._started.update({(u.task, u.kind, u.name): now for u in ready})
        return ready

    def run(self, stop: threading.Event) -> None:
        """Scan on every filesystem event (debounced) and every `rescan_s`, until `stop`."""
        self.inbox.mkdir(parents=True, exist_ok=True)
        observer = Observer()
        observer.schedule(_Wake(self._wake), str(self.inbox), recursive=True)
        try:
            observer.start()
        except OSError as error:  # e.g. the inotify watch limit: polling alone still works
            log.warning(
                "no filesystem events for %s (%s); rescanning every %.0f s",
                self.inbox,
                error,
                self.rescan_s,
            )
            observer = None
        try:
            while not stop.is_set():
                try:
                    self.scan()
                except Exception:  # the server may be briefly away: the next scan retries
                    log.exception("inbox scan failed")
                self._wake.wait(self.rescan_s)
                if stop.wait(DEBOUNCE_S if self._wake.is_set() else 0):
                    break
                self._wake.clear()
        finally:
            if observer is not None:
                observer.stop()
                observer.join()


def unbuilt_tasks(registry: Registry) -> list[str]:
    """Tasks with an accepted recording that no registered dataset contains: a preprocess that
    was interrupted (or never started) left them behind."""
    covered: dict[str, set[str]] = {}
    for dataset in registered_datasets(registry):
        covered.setdefault(dataset.task, set()).update(dataset.recording_ids)
    return sorted(
        {
            r.task
            for r in registry.recordings(status="accepted")
            if r.id not in covered.get(r.task, set())
        }
    )
