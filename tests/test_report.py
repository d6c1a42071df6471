"""Plots and `humanego report RUN`: figures that decode, the last frame of a trial's video, and
a real run's report opened and screenshotted in headless Chromium."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from flows.cli import app
from storage.datasets import open_dataset, register_dataset
from storage.registry import Registry
from storage.registry.models import Evaluation
from storage.settings import Settings
from tasks.artifacts import evaluation_markdown, latest_per_condition
from tasks.plots import training_curves_png
from tasks.report import video_thumbnail
from tests.fixtures.browser import chromium
from tests.test_policy_cli import TINY


def _evaluation(condition: str, successes: int, created: int) -> Evaluation:
    from datetime import UTC, datetime

    return Evaluation(
        id=f"eval-{condition}-{created}", run_id="run-1", policy="trained", task="serve_bread",
        condition=condition, seeds=[0, 1], trials_detail=[], trials=2, successes=successes,
        success_rate=successes / 2, ci_low=0.0, ci_high=1.0, failures={"timeout": 2 - successes},
        out_dir="unused", created_at=datetime(2026, 1, 1, created, tzinfo=UTC),
    )  # fmt: skip


def test_training_curves_are_a_png_with_a_panel_per_metric_that_skips_missing_values():
    rows = [
        {"epoch": 0, "step": 2, "train_loss": None, "position_error_mm": 50.0,
         "plan_position_error_mm": 40.0, "grasp_f1": float("nan")},
        {"epoch": 1, "step": 4, "train_loss": 0.5, "position_error_mm": 45.0,
         "plan_position_error_mm": 38.0, "grasp_f1": 0.5},
    ]  # fmt: skip
    image = Image.open(io.BytesIO(training_curves_png(rows)))
    assert image.format == "PNG" and image.width > 2 * image.height  # 3 panels in a row


def test_the_evaluation_artifact_plots_the_newest_evaluation_of_each_condition_nominal_first():
    older, newer = _evaluation("lighting", 0, 1), _evaluation("lighting", 2, 3)
    nominal = _evaluation("nominal", 1, 2)
    assert latest_per_condition([older, nominal, newer]) == [nominal, newer]
    markdown = evaluation_markdown("run-1", [older, nominal, newer])
    assert "![success per condition](data:image/png;base64," in markdown
    assert "eval-lighting-3" in markdown and "eval-lighting-1" not in markdown


def test_a_video_thumbnail_is_the_last_frame_scaled_to_the_width(tmp_path: Path):
    import av

    path = tmp_path / "trial.mp4"
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = 128, 64, "yuv420p"
        for value in [*[0] * 29, 255]:  # black, then one white frame
            frame = np.full((64, 128, 3), value, np.uint8)
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())
    thumbnail = Image.open(io.BytesIO(video_thumbnail(path, width=64)))
    assert thumbnail.size == (64, 32)
    assert np.asarray(thumbnail).mean() > 240


def test_report_names_a_run_that_is_not_registered(data_settings: Settings):
    result = CliRunner().invoke(app, ["report", "nope"])
    assert result.exit_code == 1
    (line,) = result.stderr.strip().splitlines()
    assert line == "error: training run 'nope': not in the registry (see `humanego runs`)"


@pytest.mark.slow
def test_report_of_a_trained_and_evaluated_run_opens_in_the_browser_with_its_images(
    prefect_harness: None, data_settings: Settings, small_dataset: Path, tmp_path: Path
) -> None:
    dataset = open_dataset(small_dataset)
    with Registry.from_settings(data_settings) as registry:
        register_dataset(registry, dataset)
    train = ["train", "--dataset", dataset.info.id, *(a for s in TINY for a in ("--set", s))]
    trained = CliRunner().invoke(app, train)
    assert trained.exit_code == 0, trained.output
    run_id = trained.stdout.split()[1].rstrip(":")
    # Two trials of a simulated second: the tiny policy fails both, so each has a thumbnail.
    evaluate = ["evaluate", "--run", run_id, "--trials", "2", "--set", "env.max_episode_s=1.0"]
    evaluated = CliRunner().invoke(app, evaluate)
    assert evaluated.exit_code == 0, evaluated.output
    out = tmp_path / "report" / "index.html"
    reported = CliRunner().invoke(app, ["report", run_id, "--out", str(out)])
    assert reported.exit_code == 0, reported.output
    assert reported.stdout.strip() == str(out)

    with chromium(tmp_path / "chromium-profile") as (sync_api, browser):
        page = browser.new_page()
        page.set_viewport_size({"width": 1200, "height": 900})
        page.goto(out.as_uri())
        sync_api.expect(page.get_by_role("heading", name=f"Training run {run_id}")).to_be_visible()
        loaded = "img => img.complete && img.naturalWidth > 0"
        plots = page.locator("img.plot")
        assert plots.count() == 2  # training curves, success per condition
        assert all(plots.nth(i).evaluate(loaded) for i in range(plots.count()))
        thumbnails = page.locator("img.thumbnail")
        assert thumbnails.count() == 2
        assert all(thumbnails.nth(i).evaluate(loaded) for i in range(thumbnails.count()))
        page.screenshot(path=str(tmp_path / "report.png"), full_page=True)
    assert (tmp_path / "report.png").stat().st_size > 10_000
