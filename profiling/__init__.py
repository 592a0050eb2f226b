"""Harnesses that measure the runtime: `profile` (cost per workload and device) and `evaluate`."""

import os

# Headless offscreen rendering unless the user chose a GL backend (must precede `import mujoco`).
os.environ.setdefault("MUJOCO_GL", "egl")
