"""Alembic migrations of the run registry, run programmatically by `Registry` on open."""
