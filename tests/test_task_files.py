"""A lab's own task without code (issue 30 item 5): a TOML declaration in the data dir or in
the task's inbox folder; a malformed file is one line naming the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

import schemas.task_specs
from flows.cli import app
from schemas.errors import HumanEgoError
from schemas.task_specs import TASK_FILE, get_task_spec, load_task_file
from storage.settings import get_settings

CUP_SAUCER = """
description = "Put the cup on the saucer."
arms = ["right"]
max_episode_s = 20.0

[[objects]]
name = "cup"
prompt = "red cup"
appearance = { hsv_low = [0, 120, 80], hsv_high = [8, 255, 255] }

[[objects]]
name = "saucer"
prompt = "white saucer"
appearance = { hsv_low = [0, 0, 170], hsv_high = [180, 40, 255], max_area_frac = 0.4 }
"""


@pytest.fixture
def data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A data dir in the environment; declared tasks forgotten after the test."""
    monkeypatch.setenv("HUMANEGO_DATA_DIR", str(tmp_path))
    monkeypatch.setattr(schemas.task_specs, "_TASK_SPECS", dict(schemas.task_specs._TASK_SPECS))
    monkeypatch.setattr(schemas.task_specs, "_DECLARATIONS", {})
    return tmp_path


def test_a_task_declared_in_the_data_dir_is_found_by_name(data_dir: Path) -> None:
    (data_dir / "tasks").mkdir()
    (data_dir / "tasks" / "cup_saucer.toml").write_text(CUP_SAUCER)
    get_settings()
    spec = get_task_spec("cup_saucer")
    assert [o.name for o in spec.objects] == ["cup", "saucer"]
    assert (spec.anchor, spec.arms, spec.max_episode_s) == ("cup", ["right"], 20.0)
    assert spec.object("saucer").appearance.max_area_frac == 0.4


def test_a_task_declared_in_its_inbox_folder_is_found_by_name(data_dir: Path) -> None:
    (data_dir / "inbox" / "cup_saucer").mkdir(parents=True)
    (data_dir / "inbox" / "cup_saucer" / TASK_FILE).write_text('anchor = "saucer"' + CUP_SAUCER)
    get_settings()
    assert get_task_spec("cup_saucer").anchor == "saucer"


def test_evaluating_a_declared_task_says_it_has_no_simulation(data_dir: Path) -> None:
    (data_dir / "tasks").mkdir()
    (data_dir / "tasks" / "cup_saucer.toml").write_text(CUP_SAUCER)
    result = CliRunner().invoke(app, ["evaluate", "--policy", "oracle", "--task", "cup_saucer"])
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        "error: task 'cup_saucer' has no simulation: simulated tasks are"
        " adjust_table, downstack_cups, serve_bread, water_flowers"
    ]


@pytest.mark.parametrize(
    ("change", "line"),
    [
        (("prompt = \"red cup\"", "promt = \"red cup\""),
         "objects.0.promt: not a key of a task file"),
        (('arms = ["right"]', 'arms = ["middle"]'), "arms.0: Input should be 'left' or 'right'"),
        (("hsv_low = [0, 120, 80]", "hsv_low = [0, 120]"), "objects.0.appearance.hsv_low.2: "),
        (('arms = ["right"]', 'arms = ["right"]\nanchor = "mug"'), "file: Value error, anchor"),
        (("max_episode_s = 20.0", "max_episode_s = 20.0.0"), "not TOML: "),
        (("max_episode_s = 20.0", 'name = "other"'), "name: not a key of a task file"),
    ],
)  # fmt: skip
def test_a_malformed_task_file_is_one_line_naming_the_file_and_key(tmp_path, change, line):
    path = tmp_path / "bad.toml"
    path.write_text(CUP_SAUCER.replace(*change))
    with pytest.raises(HumanEgoError) as error:
        load_task_file(path, "bad")
    message = str(error.value)
    assert "\n" not in message and message.startswith(f"{path}: {line}"), message


LAB_BREAD = """
description = "A lab's own croissant task, recorded, with no simulation."
arms = ["right"]

[[objects]]
name = "croissant"
prompt = "croissant"
elongated = true
appearance = { hsv_low = [8, 120, 90], hsv_high = [25, 255, 255] }

[[objects]]
name = "plate"
prompt = "white dinner plate"
appearance = { hsv_low = [0, 0, 170], hsv_high = [180, 40, 255], max_area_frac = 0.4 }
"""


@pytest.mark.slow
def test_a_declared_task_is_ingested_preprocessed_trained_and_plans(
    prefect_harness: None, data_settings, synthetic_uploads, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Synthetic Serve Bread recordings uploaded under a task declared only in TOML."""
    import json
    import shutil

    from flows.ingest import ingest
    from flows.preprocess import preprocess
    from tasks.policy.data import decode_jpeg, load_policy_data
    from tasks.policy.inference import Observation, Policy
    from tests.test_policy_cli import TINY

    monkeypatch.setattr(schemas.task_specs, "_TASK_SPECS", dict(schemas.task_specs._TASK_SPECS))
    tasks_dir = data_settings.local_root / "tasks"
    tasks_dir.mkdir(parents=True)
    (tasks_dir / "lab_bread.toml").write_text(LAB_BREAD)
    inbox = data_settings.inbox_dir / "lab_bread"
    inbox.mkdir(parents=True)
    for upload in synthetic_uploads(2, seed=11):
        shutil.copytree(upload, inbox / upload.name)
        (inbox / f"{upload.name}.done").touch()

    assert ingest().accepted == 2
    built = preprocess(task="lab_bread")
    assert built.episodes == 2 and not built.failures, built.failures
    args = ["train", "--dataset", built.dataset_id, "--profile", "cpu-small"]
    result = CliRunner().invoke(app, [*args, *(a for item in TINY for a in ("--set", item))])
    assert result.exit_code == 0, result.output
    [run] = json.loads(CliRunner().invoke(app, ["runs", "--json"]).stdout)
    data = load_policy_data(Path(built.dataset_path))
    obs = Observation(
        decode_jpeg(data, 10), data.ict[10], data.ict_mask[10], data.keypoints_2d[10, 2]
    )
    chunk = Policy.load(run["checkpoint"]).plan(obs)
    assert chunk.positions.shape == (50, 2, 3)
