"""Pinhole geometry: back-projection of registered depth, projection, rays onto planes."""

from __future__ import annotations

import numpy as np

from hardware.camera import Extrinsics, Intrinsics


def back_project(depth: np.ndarray, intr: Intrinsics, ext: Extrinsics, box=None) -> np.ndarray:
    """Base-frame points (N, 3) of the valid depth pixels, inside `box` (x0, y0, x1, y1) if given."""
    h, w = depth.shape
    x0, y0, x1, y1 = (0, 0, w, h) if box is None else clip_box(box, w, h)
    patch = depth[y0:y1, x0:x1]
    vs, us = np.nonzero(np.isfinite(patch) & (patch > 0))
    z = patch[vs, us].astype(float)
    u, v = us + x0, vs + y0
    cam = np.column_stack(((u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z))
    return cam @ ext.rotation.T + ext.translation


def clip_box(box, width: int, height: int) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = (round(float(b)) for b in box)
    x0, x1 = max(0, min(x0, width)), max(0, min(x1, width))
    y0, y1 = max(0, min(y0, height)), max(0, min(y1, height))
    return x0, y0, x1, y1


def project(points: np.ndarray, intr: Intrinsics, ext: Extrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and camera depths (N,) of base-frame points."""
    cam = (np.atleast_2d(points) - ext.translation) @ ext.rotation
    z = cam[:, 2]
    uv = np.column_stack((intr.fx * cam[:, 0] / z + intr.cx, intr.fy * cam[:, 1] / z + intr.cy))
    return uv, z


def ray_plane(uv: np.ndarray, intr: Intrinsics, ext: Extrinsics, height: float) -> np.ndarray:
    """Where the camera ray through pixel uv meets the horizontal plane z = height (base frame)."""
    d_cam = np.array([(uv[0] - intr.cx) / intr.fx, (uv[1] - intr.cy) / intr.fy, 1.0])
    d = ext.rotation @ d_cam
    if abs(d[2]) < 1e-9:
        raise ValueError("camera ray is parallel to the plane")
    s = (height - ext.translation[2]) / d[2]
    return ext.translation + s * d
