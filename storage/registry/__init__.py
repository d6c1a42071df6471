"""The run registry (DESIGN.md 4.6): every recording, dataset, run and evaluation, queryable."""

from storage.registry.db import Registry
from storage.registry.models import Base, DatasetRow, RecordingRow

__all__ = ["Base", "DatasetRow", "RecordingRow", "Registry"]
