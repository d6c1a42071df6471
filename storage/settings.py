"""Service settings from `HUMANEGO_*` environment variables or a TOML config file (DESIGN.md 4.7).

The config file is `HUMANEGO_CONFIG` if set, else `humanego.toml` in the working directory
when present; environment variables win over the file.
"""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path
from typing import TypeVar

from pydantic import Field, ValidationError
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from schemas.errors import HumanEgoError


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

    data_dir: Path = Field(Path("data"), description="raw/, quarantine/, artefacts/, ... live here")
    inbox: Path | None = Field(None, description="upload folder; default <data_dir>/inbox")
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

    @cached_property
    def inbox_dir(self) -> Path:
        return self.inbox if self.inbox is not None else self.data_dir / "inbox"

    @cached_property
    def registry_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'registry.db').resolve()}"

    def path(self, name: str) -> Path:
        """A data-dir subfolder (raw, quarantine, artefacts, datasets, runs, evals), created."""
        folder = self.data_dir / name
        folder.mkdir(parents=True, exist_ok=True)
        return folder


S = TypeVar("S", bound="Settings")


def load_settings(settings_cls: type[S]) -> S:
    """`settings_cls` as the environment says now (no caching: tests change the environment).

    A bad value is a user's mistake: one line naming the variable, not a validation dump.
    """
    try:
        return settings_cls()
    except ValidationError as error:
        first = error.errors()[0]
        name = ".".join(str(part) for part in first["loc"])
        raise HumanEgoError(
            f"HUMANEGO_{name.upper()} (or {name} in the config file): {first['msg']}, "
            f"got {first.get('input')!r}"
        ) from None


def get_settings() -> Settings:
    return load_settings(Settings)
