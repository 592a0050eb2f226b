"""Pinhole geometry: back-projection of registered depth, projection, rays onto planes."""

from __future__ import annotations

import numpy as np

from hardware.camera import Extrinsics, Intrinsics


def back_project(depth: np.ndarray, intr: Intrinsics, ext: Extrinsics, box=None) -> np.ndarray:
    """Base-frame points (N, 3) of the valid depth pixels, inside `box` (x0, y0, x1, y1) if given."""
    return back_project_pixels(depth, intr, ext, box)[0]


def back_project_pixels(
    depth: np.ndarray, intr: Intrinsics, ext: Extrinsics, box=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`back_project`'s points with the image row and column each came from."""
    h, w = depth.shape
    x0, y0, x1, y1 = (0, 0, w, h) if box is None else clip_box(box, w, h)
    patch = depth[y0:y1, x0:x1]
    vs, us = np.nonzero(np.isfinite(patch) & (patch > 0))
    z = patch[vs, us].astype(float)
    u, v = us + x0, vs + y0
    cam = np.column_stack(((u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z))
    return cam @ ext.rotation.T + ext.translation, v, u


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


def project_ellipsoid(
    center: np.ndarray,
    rotation: np.ndarray,
    semi_axes: np.ndarray,
    intr: Intrinsics,
    ext: Extrinsics,
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The image outline of an ellipsoid, exactly: (center uv, semi-axes in px, angle in degrees of
    the first axis from the image x axis), as `cv2.ellipse` takes them. None when the ellipsoid
    reaches behind the camera's image plane (its outline is then no ellipse).

    The dual quadric Q* = H diag(a^2, -1) H^T maps to the outline's dual conic C* = P Q* P^T
    (P = K [R^T | -R^T t]); for an ellipse of center c and shape M, C* ~ [[M - c c^T, -c], [-c^T, -1]].
    """
    h = np.eye(4)
    h[:3, :3] = np.asarray(rotation, float)
    h[:3, 3] = np.asarray(center, float)
    q_dual = h @ np.diag([*(np.asarray(semi_axes, float) ** 2), -1.0]) @ h.T
    world_to_cam = np.hstack((ext.rotation.T, -(ext.rotation.T @ ext.translation)[:, None]))
    p = intr.matrix @ world_to_cam
    c_dual = p @ q_dual @ p.T
    # the plane z_cam = 0 through the camera center is the third row of [R^T | -R^T t]: the
    # ellipsoid lies wholly in front of it when that plane does not cut it (support function)
    normal, offset = world_to_cam[2, :3], world_to_cam[2, 3]
    depth = normal @ np.asarray(center, float) + offset
    reach = np.sqrt(normal @ (h[:3, :3] * np.asarray(semi_axes, float) ** 2) @ h[:3, :3].T @ normal)
    if not depth > reach:
        return None
    c_dual = c_dual / -c_dual[2, 2]
    uv = -c_dual[:2, 2]
    shape = c_dual[:2, :2] + np.outer(uv, uv)
    evals, evecs = np.linalg.eigh((shape + shape.T) / 2)
    if not np.all(evals > 0):
        return None
    axes = np.sqrt(evals[::-1])
    major = evecs[:, 1]
    return uv, axes, float(np.degrees(np.arctan2(major[1], major[0])))
