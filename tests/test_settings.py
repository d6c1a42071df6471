"""Settings: HUMANEGO_* environment variables over an optional TOML file over defaults."""

from __future__ import annotations

from pathlib import Path

import pytest

from schemas.errors import HumanEgoError
from storage.settings import Settings, get_settings

_VARS = ("DATA_DIR", "INBOX", "DATABASE_URL", "UPLOAD_QUIET_S", "INGEST_WORKERS", "CONFIG")


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for name in _VARS:
        monkeypatch.delenv(f"HUMANEGO_{name}", raising=False)
    monkeypatch.chdir(tmp_path)  # no humanego.toml of the developer's


def test_defaults_put_everything_in_the_data_dir() -> None:
    settings = Settings()
    assert settings.inbox_dir == Path("data") / "inbox"
    assert settings.registry_url == f"sqlite:///{(Path('data') / 'registry.db').resolve()}"
    assert settings.upload_quiet_s == 10.0 and settings.ingest_workers == 2


def test_environment_variables_set_each_setting(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("HUMANEGO_DATA_DIR", str(tmp_path / "d"))
    monkeypatch.setenv("HUMANEGO_INBOX", str(tmp_path / "uploads"))
    monkeypatch.setenv("HUMANEGO_DATABASE_URL", "postgresql+psycopg://u@db/humanego")
    monkeypatch.setenv("HUMANEGO_UPLOAD_QUIET_S", "2.5")
    settings = Settings()
    assert settings.data_dir == str(tmp_path / "d")
    assert settings.inbox_dir == tmp_path / "uploads"
    assert settings.registry_url == "postgresql+psycopg://u@db/humanego"
    assert settings.upload_quiet_s == 2.5


def test_config_file_is_read_and_environment_wins(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    config = tmp_path / "lab.toml"
    config.write_text('data_dir = "/srv/humanego"\nupload_quiet_s = 30\n')
    monkeypatch.setenv("HUMANEGO_CONFIG", str(config))
    assert Settings().data_dir == "/srv/humanego"
    monkeypatch.setenv("HUMANEGO_UPLOAD_QUIET_S", "1")
    assert (Settings().upload_quiet_s, Settings().data_dir) == (1.0, "/srv/humanego")


def test_humanego_toml_in_the_working_directory_is_the_default_config(tmp_path: Path) -> None:
    (tmp_path / "humanego.toml").write_text("ingest_workers = 4\n")
    assert Settings().ingest_workers == 4


def test_bad_value_is_one_line_naming_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HUMANEGO_INGEST_WORKERS", "0")
    with pytest.raises(HumanEgoError, match=r"^HUMANEGO_INGEST_WORKERS .*greater than or equal"):
        get_settings()


def test_missing_config_file_is_an_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HUMANEGO_CONFIG", str(tmp_path / "nope.toml"))
    with pytest.raises(HumanEgoError, match=r"nope\.toml: a TOML file that exists"):
        get_settings()


def test_path_creates_the_data_dir_subfolder(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("HUMANEGO_DATA_DIR", str(tmp_path / "d"))
    assert Settings().path("raw").is_dir()
