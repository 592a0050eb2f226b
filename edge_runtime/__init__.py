"""edge-runtime: a runtime safety shield and edge scheduler for VLA-driven arms."""

import os

# Headless offscreen rendering unless the user chose a GL backend (must precede `import mujoco`).
os.environ.setdefault("MUJOCO_GL", "egl")


__version__ = "0.1.0"
