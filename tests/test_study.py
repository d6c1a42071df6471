"""`humanego study`: point plans and keys, pooled Wilson summaries, the plot and CSV, and the data
efficiency study end to end on synthetic demonstrations, killed and resumed without retraining
its finished points."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from PIL import Image
from prefect.deployments import run_deployment
from prefect.settings import PREFECT_API_URL, temporary_settings
from sqlalchemy import select
from typer.testing import CliRunner

import flows.study
from flows.cli import app
from flows.deployments import STUDIES, TRAIN
from sim_eval.tasks import get_task
from storage.datasets import open_dataset, register_dataset
from storage.evaluations import evaluations
from storage.registry import Registry
from storage.registry.models import Evaluation, Study, StudyPoint
from storage.settings import Settings
from storage.studies import study_points
from storage.training_runs import training_runs
from tasks.artifacts import artifact_key
from tasks.plots import study_plots
from tasks.policy.config import resolve_config
from tasks.study import (
    ablation_plan,
    conditions_plan,
    data_efficiency_plan,
    episodes_for,
    episodes_missing,
    point_key,
    rows_csv,
    summarise,
)
from tests.fixtures.browser import chromium
from tests.test_policy_cli import TINY
from tests.test_service import Service, service  # noqa: F401 (service: the real one, a fixture)

# Trials of a simulated second with a 4-step policy, on quicker renders of the synthetic uploads.
# `--minutes 0.7,1` are two and three uploads of about 21 s: the fewest that give a dataset a
# validation recording, and one more.
EVAL_FAST = ["--trials", "1", "--eval-set", "env.max_episode_s=1.0"]
FAST = [*(a for s in TINY for a in ("--set", s)), *EVAL_FAST, "--synth-set", "render_size=256"]


def _evaluation(eid: str, successes: int, trials: int) -> Evaluation:
    return Evaluation(id=eid, run_id="r", policy="trained", task="serve_bread",
                      condition="nominal", seeds=[], trials_detail=[], trials=trials,
                      successes=successes, success_rate=successes / trials, ci_low=0.0,
                      ci_high=1.0, failures={}, out_dir="unused")  # fmt: skip


def _point(label: str, x: float | None, seed: int, run: str) -> StudyPoint:
    return StudyPoint(study_id="s", name=f"{label}-{seed}", key=f"{label}-{seed}",
                      group="minutes", label=label, x=x, seed=seed, run_id=run)  # fmt: skip


def test_a_data_efficiency_plan_has_every_minutes_and_training_seed_fewest_minutes_first():
    plan = data_efficiency_plan([8, 4], seeds=2)
    assert [(p.minutes, p.seed) for p in plan] == [(4, 0), (4, 1), (8, 0), (8, 1)]
    assert plan[1].overrides == ("train.seed=1",) and plan[0].label == "4 min"


def test_ablation_variants_switch_the_inputs_and_heads_of_section_4_4():
    plan = ablation_plan(representation_minutes=30, auxiliary_minutes=15, seeds=1)
    model = {p.label: resolve_config("cpu-small", list(p.overrides)).model for p in plan}
    assert [p.label for p in plan] == ["image only", "ICT only", "image + ICT", "none",
                                       "object motion", "2D trace", "latent consistency",
                                       "all three"]  # fmt: skip
    assert (model["image only"].use_image, model["image only"].use_ict) == (True, False)
    assert (model["ICT only"].use_image, model["ICT only"].use_ict) == (False, True)
    heads = {label: (m.object_motion, m.trace_2d, m.latent_consistency) for label, m in
             model.items()}  # fmt: skip
    assert heads["none"] == (False, False, False) and heads["all three"] == (True, True, True)
    assert heads["2D trace"] == (False, True, False)
    assert {p.minutes for p in plan if p.group.startswith("auxiliary")} == {15}


def test_conditions_come_nominal_first():
    assert [p.label for p in conditions_plan(["lighting", "nominal"])] == ["nominal", "lighting"]


def test_a_point_key_ignores_how_fast_trials_run_but_not_what_they_measure():
    base = {"trials": 40, "condition": "nominal", "workers": 1, "torch_threads": 1}
    key = point_key("ds", None, {"a": 1}, base)
    assert point_key("ds", None, {"a": 1}, {**base, "workers": 4}) == key
    assert point_key("ds", None, {"a": 1}, {**base, "trials": 20}) != key
    assert point_key("ds", None, {"a": 2}, base) != key
    assert point_key("ds2", None, {"a": 1}, base) != key


def test_minutes_take_the_fewest_leading_demonstrations_and_say_how_many_are_missing():
    durations = [20.0, 22.0, 21.0]
    assert episodes_for(durations, 0.7) == 2  # 42 s
    assert episodes_for(durations, 1.0) == 3
    assert episodes_for(durations, 1.1) is None
    assert episodes_missing(durations, 1.0, nominal_s=30.0) == 0
    assert episodes_missing(durations, 2.0, nominal_s=30.0) == 3  # 57 s left at 21 s each
    assert episodes_missing([], 1.0, nominal_s=21.0) == 3


def test_a_summary_pools_training_seeds_with_a_wilson_interval_and_writes_a_csv():
    points = [
        (_point("4 min", 4.0, 0, "run-a"), _evaluation("e1", 3, 4)),
        (_point("4 min", 4.0, 1, "run-b"), _evaluation("e2", 1, 4)),
        (_point("8 min", 8.0, 0, "run-c"), _evaluation("e3", 4, 4)),
    ]
    rows = summarise(points, lambda k, n: (k / n - 0.1, min(1.0, k / n + 0.1)))
    first, second = rows
    assert (first.successes, first.trials, first.success_rate) == (4, 8, 0.5)
    assert first.seed_rates == [0.75, 0.25] and first.runs == ["run-a", "run-b"]
    assert (first.ci_low, second.ci_high) == pytest.approx((0.4, 1.0))
    table = list(csv.DictReader(io.StringIO(rows_csv(rows))))
    assert [r["x"] for r in table] == ["4", "8"]
    assert table[0]["evaluations"] == "e1 e2" and table[0]["success_rate"] == "0.5000"


@pytest.mark.parametrize("x", [4.0, None])
def test_a_study_plot_is_a_png_and_an_svg(x):
    points = [
        (_point("a", x, 0, "r"), _evaluation("e1", 1, 2)),
        (_point("b", None if x is None else 8.0, 0, "r"), _evaluation("e2", 2, 2)),
    ]
    png, svg = study_plots(summarise(points, lambda k, n: (0.0, 1.0)), "a study")
    assert Image.open(io.BytesIO(png)).format == "PNG"
    assert svg.lstrip().startswith(b"<?xml") and b"<svg" in svg


def _csv(path: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(Path(path).read_text())))


def _runs(settings: Settings) -> list[str]:
    with Registry.from_settings(settings) as registry:
        return [r.id for r in training_runs(registry)]


def _points(settings: Settings, study_id: str) -> dict[str, tuple[str, str]]:
    """label -> (run id, evaluation id) of a study's evaluated points."""
    with Registry.from_settings(settings) as registry:
        return {p.label: (p.run_id, e.id) for p, e in study_points(registry, study_id)}


def test_a_killed_data_efficiency_study_resumes_without_retraining_its_finished_point(
    prefect_harness: None, data_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    train, trained = flows.study.train, []

    def train_counted(**kwargs) -> str:
        trained.append(train(**kwargs))
        return trained[-1]

    def train_then_die(**kwargs) -> str:
        if trained:  # the second point's training: the machine goes down
            raise KeyboardInterrupt
        return train_counted(**kwargs)

    args = ["study", "data-efficiency", "--task", "serve_bread", "--minutes", "0.7,1",
            "--seeds", "1", *FAST]  # fmt: skip
    monkeypatch.setattr(flows.study, "train", train_then_die)
    killed = CliRunner().invoke(app, args)
    assert killed.exit_code != 0
    assert _runs(data_settings) == trained  # one run, and its point evaluated

    monkeypatch.setattr(flows.study, "train", train_counted)
    resumed = CliRunner().invoke(app, args)
    assert resumed.exit_code == 0, resumed.output
    study_id, _, _ = resumed.stdout.partition(":")
    study_id = study_id.removeprefix("study ")
    assert "2 points (1 reused)" in resumed.stdout
    points = _points(data_settings, study_id)
    assert points["0.7 min"][0] == trained[0]  # the finished point's run, not a new one
    assert len(trained) == 2 and _runs(data_settings) == trained

    png, svg, csv_path = resumed.stdout.strip().splitlines()[-3:]
    assert Image.open(png).format == "PNG" and Path(svg).read_text().count("<svg") == 1
    table = _csv(csv_path)
    assert [(r["label"], r["trials"]) for r in table] == [("0.7 min", "1"), ("1 min", "1")]
    again = CliRunner().invoke(app, args)  # a finished study: nothing trains or evaluates
    assert again.exit_code == 0 and "2 points (2 reused)" in again.stdout
    assert len(trained) == 2


def test_bad_study_input_is_one_error_line_before_any_work(data_settings: Settings) -> None:
    cases = {
        ("--eval-set", "condition=fog"): "error: unknown condition 'fog': expected one of nominal",
        ("--set", "nope=1"): "error: --set nope: unknown key; known keys: profile",
        ("--minutes", "4,x"): "error: --minutes 4,x: expected positive numbers separated by commas",
    }
    for bad, message in cases.items():
        result = CliRunner().invoke(app, ["study", "data-efficiency", *bad])
        assert result.exit_code == 1
        (line,) = result.stderr.strip().splitlines()
        assert line.startswith(message)
    assert _runs(data_settings) == []


HUMANEGO = str(Path(sys.executable).parent / "humanego")


def _wait_for(check, what: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(2)


@pytest.mark.slow
def test_the_issue_study_killed_after_its_first_point_resumes_with_that_points_run(
    data_settings: Settings, tmp_path: Path
) -> None:
    """Issue 35's acceptance: `--minutes 2,4 --seeds 1` with small step counts, its process
    killed (SIGKILL, process group) once the first point is evaluated, then run again."""
    args = ["study", "data-efficiency", "--task", "serve_bread", "--minutes", "2,4",
            "--seeds", "1", *FAST]  # fmt: skip
    command = [HUMANEGO, *args]
    env = {**os.environ, "HUMANEGO_SERVER_IDLE_S": "60"}
    Registry.from_settings(data_settings).close()  # migrated before two processes open it
    log = (tmp_path / "killed.log").open("w")
    first = subprocess.Popen(command, env=env, stdout=log, stderr=log, start_new_session=True)

    def first_point_done() -> bool:
        assert first.poll() is None, (tmp_path / "killed.log").read_text()[-3000:]
        evaluated = select(StudyPoint).where(StudyPoint.evaluation_id.is_not(None))
        with Registry.from_settings(data_settings) as registry, registry.transaction() as session:
            return len(list(session.scalars(evaluated))) == 1

    _wait_for(first_point_done, "the first point's evaluation", 1800)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    (run_of_first,) = [r for r in _runs(data_settings)]

    resumed = subprocess.run(command, env=env, capture_output=True, text=True, timeout=1800)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "2 points (1 reused)" in resumed.stdout
    study_id = resumed.stdout.split(":")[0].removeprefix("study ")
    points = _points(data_settings, study_id)
    assert points["2 min"][0] == run_of_first
    assert len(_runs(data_settings)) == 2
    table = _csv(resumed.stdout.strip().splitlines()[-1])
    assert [r["label"] for r in table] == ["2 min", "4 min"]
    subprocess.run([HUMANEGO, "server", "stop"], env=env, timeout=120)


def test_a_conditions_study_evaluates_a_run_in_every_condition_nominal_first_and_reruns_free(
    prefect_harness: None, data_settings: Settings, small_dataset: Path
) -> None:
    dataset = open_dataset(small_dataset)
    with Registry.from_settings(data_settings) as registry:
        register_dataset(registry, dataset)
    trained = CliRunner().invoke(
        app, ["train", "--dataset", dataset.info.id, *(a for s in TINY for a in ("--set", s))]
    )
    assert trained.exit_code == 0, trained.output
    run_id = trained.stdout.split()[1].rstrip(":")
    args = ["study", "conditions", "--run", run_id, *EVAL_FAST]
    studied = CliRunner().invoke(app, args)
    assert studied.exit_code == 0, studied.output
    conditions = get_task("serve_bread").conditions
    assert f"{len(conditions)} points (0 reused)" in studied.stdout
    table = _csv(studied.stdout.strip().splitlines()[-1])
    assert [r["label"] for r in table] == ["nominal", *(c for c in conditions if c != "nominal")]
    with Registry.from_settings(data_settings) as registry:
        evaluated = {(e.run_id, e.condition) for e in evaluations(registry)}
    assert evaluated == {(run_id, c) for c in conditions}
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0 and f"{len(conditions)} points ({len(conditions)} reused)" in (
        again.stdout
    )


@pytest.mark.slow
def test_an_ablation_study_trains_each_variant_once_and_shares_the_full_model_between_studies(
    prefect_harness: None, data_settings: Settings
) -> None:
    """At equal minutes "image + ICT" and "all three" are the same experiment: one training."""
    args = ["study", "ablation", "--task", "serve_bread", "--representation-minutes", "0.7",
            "--auxiliary-minutes", "0.7", *FAST]  # fmt: skip
    studied = CliRunner().invoke(app, args)
    assert studied.exit_code == 0, studied.output
    assert "8 points (1 reused)" in studied.stdout
    runs = _runs(data_settings)
    assert len(runs) == 7
    with Registry.from_settings(data_settings) as registry:
        configs = {r.id: r.config["model"] for r in training_runs(registry)}
    heads = sorted((m["use_image"], m["use_ict"], m["object_motion"], m["trace_2d"],
                    m["latent_consistency"]) for m in configs.values())  # fmt: skip
    assert heads == sorted([(True, False, True, True, True), (False, True, True, True, True),
                            (True, True, True, True, True), (True, True, False, False, False),
                            (True, True, True, False, False), (True, True, False, True, False),
                            (True, True, False, False, True)])  # fmt: skip


@pytest.mark.slow
def test_the_dashboard_lists_the_study_deployments_and_shows_a_studys_plot_artifact(
    request: pytest.FixtureRequest, small_dataset: Path, tmp_path: Path
) -> None:
    """A conditions study run from its deployment on the real service, then seen in the UI."""
    served: Service = request.getfixturevalue("service")  # tests/test_service.py's
    dataset = open_dataset(small_dataset)
    with Registry(f"sqlite:///{served.data_dir / 'registry.db'}") as registry:
        register_dataset(registry, dataset)
    served.start()
    with temporary_settings({PREFECT_API_URL: served.api}):
        trained = run_deployment(
            TRAIN, parameters={"dataset_id": dataset.info.id, "overrides": TINY}, timeout=900
        )
        assert trained.state is not None and trained.state.is_completed(), trained.state
        with Registry(f"sqlite:///{served.data_dir / 'registry.db'}") as registry:
            (run,) = training_runs(registry)
        evaluation = {"trials": 1, "env": {"max_episode_s": 1.0}}
        studied = run_deployment(
            STUDIES[2], parameters={"run_id": run.id, "evaluation": evaluation}, timeout=900
        )
        assert studied.state is not None and studied.state.is_completed(), studied.state
    registry = Registry(f"sqlite:///{served.data_dir / 'registry.db'}")
    with registry, registry.transaction() as session:
        (study_id,) = session.scalars(select(Study.id))
    with chromium(tmp_path / "chromium-profile") as (sync_api, browser):
        sync_api.expect.set_options(timeout=120_000)  # the UI loads slowly on two busy cores
        ui = f"http://127.0.0.1:{served.port}"
        page = browser.new_page()
        page.set_viewport_size({"width": 1800, "height": 1000})
        page.set_default_timeout(120_000)
        page.goto(f"{ui}/deployments")
        with contextlib.suppress(sync_api.TimeoutError):  # "Join the Prefect Community"
            page.get_by_role("button", name="Skip").click(timeout=30_000)  # first visit only
        for name in ("data-efficiency", "ablation", "conditions"):
            sync_api.expect(page.get_by_role("link", name=name, exact=True).first).to_be_visible()
        (artifact,) = httpx.post(
            f"{served.api}/artifacts/filter",
            json={"artifacts": {"key": {"any_": [artifact_key("study", study_id)]}}},
            timeout=30,
        ).json()
        page.goto(f"{ui}/artifacts/artifact/{artifact['id']}")
        sync_api.expect(page.get_by_role("heading", name=f"Conditions: {run.id}")).to_be_visible()
        plot = page.locator("img[src^='data:image/png']").first
        sync_api.expect(plot).to_be_visible()
        assert plot.evaluate("img => img.complete && img.naturalWidth > 0")
        page.screenshot(path=str(tmp_path / "study.png"), full_page=True)
    assert (tmp_path / "study.png").stat().st_size > 10_000
    served.stop()
