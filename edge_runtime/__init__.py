"""edge-runtime: a runtime safety shield and edge scheduler for VLA-driven arms."""

import os
import time

# When this process began its work, for the startup figure: taken here, at the first import, because
# the process's own start time also counts whatever a shell ran before exec-ing this program.
IMPORTED_AT = time.time()

# Headless offscreen rendering unless the user chose a GL backend (must precede `import mujoco`).
os.environ.setdefault("MUJOCO_GL", "egl")


__version__ = "0.1.0"
