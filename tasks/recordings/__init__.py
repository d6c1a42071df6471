"""Recording readers (DESIGN.md 4.1): Aria VRS + MPS uploads and frames recordings."""

from __future__ import annotations

from pathlib import Path

from schemas.errors import InvalidRecordingError
from tasks.recordings.aria import AriaRecording, mps_folder_for
from tasks.recordings.frames import RECORDING_JSON, FramesRecording

AnyRecording = AriaRecording | FramesRecording

_LAYOUTS = (
    "a <name>.vrs file beside mps_<name>_vrs/, a folder holding that pair, "
    f"or a frames-recording folder with {RECORDING_JSON}"
)


def aria_vrs_path(path: Path) -> Path | None:
    """The VRS file an Aria upload path stands for (the file, its MPS folder, or their folder)."""
    if path.suffix == ".vrs":
        return path
    name = path.name
    if path.is_dir() and name.startswith("mps_") and name.endswith("_vrs"):
        return path.parent / f"{name[4:-4]}.vrs"
    if path.is_dir() and not (path / RECORDING_JSON).exists():
        vrs_files = sorted(path.glob("*.vrs"))
        if len(vrs_files) == 1:
            return vrs_files[0]
        mps_dirs = sorted(p for p in path.glob("mps_*_vrs") if p.is_dir())
        if not vrs_files and len(mps_dirs) == 1:  # the VRS file is missing: say which one
            return path / f"{mps_dirs[0].name[4:-4]}.vrs"
    return None


def open_recording(path: Path) -> AnyRecording:
    """Open any supported recording (both kinds satisfy `schemas.recording.Recording`).

    Raises InvalidRecordingError naming the file, the field and what was expected.
    """
    path = Path(path)
    if not path.exists():
        raise InvalidRecordingError(path, "path", f"an existing recording: {_LAYOUTS}")
    if path.is_dir() and (path / RECORDING_JSON).exists():
        return FramesRecording(path)
    vrs_path = aria_vrs_path(path)
    if vrs_path is None:
        raise InvalidRecordingError(path, "layout", _LAYOUTS)
    return AriaRecording(vrs_path, mps_folder_for(vrs_path))


__all__ = ["AnyRecording", "AriaRecording", "FramesRecording", "aria_vrs_path", "open_recording"]
