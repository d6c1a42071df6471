"""Test configuration: fixtures live in tests/fixtures/, one module per area."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

pytest_plugins = [
    "tests.fixtures.recordings",
    "tests.fixtures.registry",
    "tests.fixtures.synthetic",
    "tests.fixtures.datasets",
    "tests.fixtures.prefect",
    "tests.fixtures.visual",
    "tests.fixtures.objects",
    "tests.fixtures.hands",
    "tests.fixtures.object_store",
    "tests.fixtures.disk",
]
