"""Alembic environment: `Registry` passes an open connection in `config.attributes`.

Nobody needs an alembic.ini; `storage.registry.db.alembic_config` builds the config. To add a
table: append its model to `storage/registry/models.py` and a file
`versions/000N_<name>.py` with `revision = "000N_<name>"` and `down_revision` the previous id.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine

from storage.registry.models import Base

config = context.config


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is None:  # the alembic command line, given -x url=... or sqlalchemy.url
        url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option(
            "sqlalchemy.url"
        )
        with create_engine(url).connect() as connection:
            _run(connection)
        return
    _run(connection)


def _run(connection) -> None:  # type: ignore[no-untyped-def]
    context.configure(
        connection=connection,
        target_metadata=Base.metadata,
        render_as_batch=connection.dialect.name == "sqlite",  # SQLite ALTER TABLE via copies
    )
    with context.begin_transaction():
        context.run_migrations()


run_migrations_online()
