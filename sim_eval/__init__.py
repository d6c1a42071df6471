"""MuJoCo simulation: task scenes, the simulated robot and its evaluation, synthetic demonstrations.

Rendering is offscreen (DESIGN.md 10): EGL unless the caller already chose a backend. Set here,
before any submodule imports mujoco, which fixes its GL backend at import time (this matters in
spawned worker processes, which import sim_eval fresh).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
