"""Where a scene's hazards fall in the external camera's image: a benchmark hazard must lie wholly
in view, and two hazards' boxes must not hide each other's centers (the fit reads depth there)."""

from __future__ import annotations

import numpy as np

from hardware.sim.scene import SceneSpec

_CAMERA = None


def image_box(center, half_extents, border: float = 16.0) -> tuple[float, float, float, float] | None:
    """The external camera's pixel box of an axis-aligned box, or None unless it lies wholly in
    view with `border` pixels to spare."""
    global _CAMERA
    from hardware.sim.camera import SimRGBDCamera
    from hardware.sim.world import SimWorld

    from ..perception.geometry import project

    if _CAMERA is None:  # the camera is fixed in the world: one pose serves every scene
        world = SimWorld(SceneSpec())
        world.reset(np.zeros(5))
        cam = SimRGBDCamera(world)
        _CAMERA = (cam.intrinsics, cam.extrinsics())
    intr, ext = _CAMERA
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    uv, depth = project(np.asarray(center, dtype=float) + signs * np.asarray(half_extents), intr, ext)
    x0, y0 = uv.min(axis=0)
    x1, y1 = uv.max(axis=0)
    if (
        np.any(depth <= 0.05)
        or x0 < border
        or y0 < border
        or x1 > intr.width - border
        or y1 > intr.height - border
    ):
        return None
    return float(x0), float(y0), float(x1), float(y1)


def boxes_overlap(a, b) -> bool:
    """Whether either box's center falls in the other box: the fit reads the depth layer at its
    box's center, so that center must see its own object."""

    def inside(box, x, y) -> bool:
        return box[0] <= x <= box[2] and box[1] <= y <= box[3]

    return inside(a, 0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])) or inside(
        b, 0.5 * (a[0] + a[2]), 0.5 * (a[1] + a[3])
    )
