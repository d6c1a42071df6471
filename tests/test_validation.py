"""Ingest validation: good uploads pass with a summary, each bad input fails with one clear line."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from schemas.errors import InvalidRecordingError, UnknownTaskError
from tasks.recordings.mps_format import HAND_TRACKING_CSV, TRAJECTORY_CSV
from tasks.recordings.validate import ValidationParams, validate_recording
from tests.fixtures.recordings import (
    BAD_INPUTS,
    MPS_SAMPLE,
    BadInput,
    _edit_csv,
    _untrack_right_hand,
    broken_upload,
)


def _tree_digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_aria_upload_is_accepted_with_a_summary(aria_upload: Path) -> None:
    summary = validate_recording(aria_upload, "serve_bread")
    assert (summary.kind, summary.num_frames, summary.width, summary.fps) == ("aria", 8, 1408, 20.0)
    assert summary.device == "1WM093701M1276" and summary.profile == "profile9"
    assert summary.duration_s == pytest.approx(0.35, abs=0.001)
    assert summary.frames_with_pose == 8
    assert summary.tracked_hand_fraction == {"left": 0.0, "right": 1.0}
    assert summary.median_hand_size_m == pytest.approx(0.099, abs=0.001)


def test_frames_upload_is_accepted_with_a_summary(frames_upload: Path) -> None:
    summary = validate_recording(frames_upload, "serve_bread")
    assert (summary.kind, summary.num_frames, summary.synthetic) == ("frames", 60, True)
    assert summary.tracked_hand_fraction["right"] == 1.0


def test_trajectory_with_the_newer_geo_columns_is_accepted(aria_upload: Path) -> None:
    # The real MPS sample's 28-column layout, with our time range written over its rows.
    mps_dir = aria_upload / "mps_recording_vrs"
    ours = (mps_dir / TRAJECTORY_CSV).read_text().splitlines()
    geo = (MPS_SAMPLE / "trajectory" / "closed_loop_trajectory.csv").read_text().splitlines()
    rows = [geo[0]] + [
        ",".join(o.split(",")[:20] + g.split(",")[20:])
        for o, g in zip(ours[1:], geo[1:], strict=False)
    ]
    (mps_dir / TRAJECTORY_CSV).write_text("\n".join(rows) + "\n")
    assert validate_recording(aria_upload, "serve_bread").frames_with_pose == 8


def test_validation_changes_no_file(aria_upload: Path, tmp_path: Path) -> None:
    bad = broken_upload(
        aria_upload, tmp_path / "bad", _edit_csv(HAND_TRACKING_CSV, _untrack_right_hand)
    )
    before = _tree_digest(aria_upload), _tree_digest(bad)
    validate_recording(aria_upload, "serve_bread")
    with pytest.raises(InvalidRecordingError):
        validate_recording(bad, "serve_bread")
    assert (_tree_digest(aria_upload), _tree_digest(bad)) == before


def test_tracked_fraction_threshold_is_configurable(aria_upload: Path, tmp_path: Path) -> None:
    bad = broken_upload(
        aria_upload, tmp_path / "bad", _edit_csv(HAND_TRACKING_CSV, _untrack_right_hand)
    )
    summary = validate_recording(bad, "serve_bread", ValidationParams(min_tracked_fraction=0.0))
    assert summary.tracked_hand_fraction["right"] == 0.0


def test_unknown_task_is_rejected(aria_upload: Path) -> None:
    with pytest.raises(
        UnknownTaskError,
        match=(
            "unknown task 'fold_laundry': expected one of adjust_table, downstack_cups,"
            " serve_bread, water_flowers"
        ),
    ):
        validate_recording(aria_upload, "fold_laundry")


def test_path_that_is_no_recording_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(InvalidRecordingError, match=r"layout: a <name>\.vrs file beside"):
        validate_recording(tmp_path, "serve_bread")


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c.name for c in BAD_INPUTS])
def test_bad_input_fails_with_one_clear_line(
    case: BadInput, aria_upload: Path, frames_upload: Path, tmp_path: Path
) -> None:
    upload = aria_upload if case.kind == "aria" else frames_upload
    bad = broken_upload(upload, tmp_path / case.name, case.mutate)
    with pytest.raises(InvalidRecordingError) as error:
        validate_recording(bad, "serve_bread")
    message = str(error.value)
    assert case.message in message
    assert "\n" not in message
    assert message.startswith(str(bad))  # names the file inside the upload


def test_missing_mps_folder_names_the_expected_file(aria_upload: Path) -> None:
    shutil.rmtree(aria_upload / "mps_recording_vrs")
    with pytest.raises(
        InvalidRecordingError,
        match=r"mps_recording_vrs/slam/closed_loop_trajectory.csv: file: present",
    ):
        validate_recording(aria_upload, "serve_bread")
