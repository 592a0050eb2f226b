"""Hardware backends (arm, camera) and their descriptions; imports nothing from the runtime."""

import os

# Headless offscreen rendering unless the user chose a GL backend (must precede `import mujoco`).
os.environ.setdefault("MUJOCO_GL", "egl")
