"""Service settings from `HUMANEGO_*` environment variables or a TOML config file (DESIGN.md 4.7).

The config file is `HUMANEGO_CONFIG` if set, else `humanego.toml` in the working directory
when present; environment variables win over the file.
"""

from __future__ import annotations

import os
import tempfile
from functools import cached_property
from pathlib import Path
from typing import TypeVar

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from schemas.errors import HumanEgoError, first_validation_error
from schemas.task_specs import declare_task_folders
from storage.location import Location, check_data_dir, disk_faults, is_url, store_location


def _config_file() -> Path | None:
    explicit = os.environ.get("HUMANEGO_CONFIG")
    if explicit:
        if not Path(explicit).is_file():
            raise HumanEgoError(f"HUMANEGO_CONFIG: {explicit}: a TOML file that exists")
        return Path(explicit)
    default = Path("humanego.toml")
    return default if default.exists() else None


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HUMANEGO_", extra="ignore")

    data_dir: str = Field(
        "data",
        description="raw/, artefacts/, datasets/ (and by default the local folders): a folder, "
        "or an fsspec URL (s3://bucket/prefix) that workers on several machines share",
    )
    local_dir: Path | None = Field(
        None,
        description="this machine's folders: inbox/, ingesting/, quarantine/, prefect/, runs/, "
        "evals/, registry.db; default the data dir, or ./data when the data dir is a URL",
    )
    cache_dir: Path = Field(
        Path(tempfile.gettempdir()) / "humanego-cache",
        description="local copies of an object-store data dir's folders, for readers of files",
    )
    inbox: Path | None = Field(None, description="upload folder; default <local_dir>/inbox")
    database_url: str | None = Field(
        None, description="SQLAlchemy URL of the run registry; default SQLite in the data dir"
    )
    upload_quiet_s: float = Field(
        10.0, description="an upload without a .done marker is complete after this long unchanged"
    )
    ingest_workers: int = Field(2, ge=1, description="bound of the ingest thread pool")

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        config = _config_file()
        if config is not None:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=config))
        return tuple(sources)

    @field_validator("data_dir")
    @classmethod
    def _path_or_fsspec_url(cls, value: str) -> str:
        return check_data_dir(value)

    @model_validator(mode="after")
    def _registry_every_machine_reaches(self) -> Settings:
        """Fail before any work: the default SQLite registry is a file on one machine's disk."""
        if is_url(self.data_dir) and not self.database_url:
            raise HumanEgoError(
                f"HUMANEGO_DATA_DIR={self.data_dir}: an object-store data dir needs "
                "HUMANEGO_DATABASE_URL (a PostgreSQL registry every machine reaches); "
                "the default SQLite registry is a local file"
            )
        return self

    @cached_property
    def local_root(self) -> Path:
        if self.local_dir is not None:
            return self.local_dir
        return Path("data") if is_url(self.data_dir) else Path(self.data_dir)

    @cached_property
    def inbox_dir(self) -> Path:
        return self.inbox if self.inbox is not None else self.local_root / "inbox"

    @cached_property
    def registry_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.local_root / 'registry.db').resolve()}"

    def path(self, name: str) -> Path:
        """A local subfolder (ingesting, quarantine, prefect, runs, evals), created."""
        folder = self.local_root / name
        with disk_faults(f"data dir {self.local_root}"):
            folder.mkdir(parents=True, exist_ok=True)
        return folder

    def store(self, name: str) -> Location:
        """A shared store (raw, artefacts, datasets): a data-dir folder or a prefix of its URL."""
        return store_location(self.data_dir, name, self.cache_dir)


S = TypeVar("S", bound="Settings")


def load_settings(settings_cls: type[S]) -> S:
    """`settings_cls` as the environment says now (no caching: tests change the environment).

    A bad value is a user's mistake: one line naming the variable, not a validation dump.
    """
    try:
        return settings_cls()
    except ValidationError as error:
        name, message, value = first_validation_error(error)
        raise HumanEgoError(
            f"HUMANEGO_{name.upper()} (or {name} in the config file): {message}, got {value!r}"
        ) from None


def get_settings() -> Settings:
    settings = load_settings(Settings)
    declare_task_folders(settings.local_root / "tasks", settings.inbox_dir)  # lab tasks (TOML)
    return settings
