"""Reset-time hazard fit: detection boxes crop registered depth -> base-frame points -> filters ->
minimum-volume enclosing ellipsoid.

Filters, in order, for each view:
0. the arm itself, where its guard ellipsoids at the frame's joint state are given: depth pixels
   inside a guard grown by `arm_pad` are dropped before anything else (a self-filter: a link in
   front of the hazard would otherwise set the box's depth layer, and the fit would be the arm);
1. workspace: above the table plane and within reach of the base;
2. outliers: only the depth layer of the box's center (drops background and foreground seen
   through the box), then points far from the median (a MAD bound);
3. density, after the views are fused: a voxel grid that drops sparse voxels (speckle) and keeps
   one centroid per voxel.

Back-half completion (`complete_back`, single views): a camera sees only the front of the hazard,
so an ellipsoid around the visible points sits too close to the camera, by up to the object's
radius. Assuming a hazard that stands upright with a roughly symmetric footprint (a bottle, a box,
a mug), the footprint's center lies one half-width (measured across the view ray) behind the
nearest visible surface; the visible points are mirrored through that vertical axis before the
MVEE. `HazardFit.completion_m` is how far that moved the center.

A fit with too few points is refused with a reason, never returned.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hardware.camera import RGBDFrame

from ..shield import Ellipsoid, fit_mvee
from .detector import Detection
from .geometry import back_project, back_project_pixels, clip_box


class FitRefused(ValueError):
    """The fit was refused; the message says why."""


@dataclass(frozen=True)
class FitConfig:
    table_z: float = 0.0
    min_height: float = 0.004  # above the table plane
    max_height: float = 0.5
    max_radius: float = 0.7  # from the robot base
    depth_band: float = 0.06  # metres around the median depth of the box center
    mad_k: float = 4.0
    voxel: float = 0.004
    min_voxel_points: int = 2
    min_points: int = 50
    complete_back: bool = True
    arm_pad: float = 0.01  # m: the guards grown by this much when the arm's pixels are dropped


@dataclass(frozen=True)
class HazardFit:
    ellipsoid: Ellipsoid
    n_points: int  # voxel centroids the MVEE saw
    n_raw: int  # valid depth pixels in the boxes
    kept_fraction: float
    views: int
    completion_m: float = 0.0  # how far back-half completion moved the center


def without_arm(frame: RGBDFrame, box, arm: Sequence[Ellipsoid], pad: float) -> np.ndarray:
    """The frame's depth with the pixels of `box` whose points lie inside any of the arm's guard
    ellipsoids (each semi-axis grown by `pad`) made invalid (0)."""
    pts, rows, cols = back_project_pixels(frame.depth, frame.intrinsics, frame.extrinsics, box)
    inside = np.zeros(len(pts), dtype=bool)
    for guard in arm:
        inside |= guard.inflated(pad).contains(pts)
    depth = frame.depth.copy()
    depth[rows[inside], cols[inside]] = 0.0
    return depth


def _view_points(
    frame: RGBDFrame, det: Detection, cfg: FitConfig, arm: Sequence[Ellipsoid] = ()
) -> tuple[np.ndarray, int]:
    h, w = frame.depth.shape
    x0, y0, x1, y1 = clip_box(det.box, w, h)
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise FitRefused(f"box {tuple(det.box)} is empty or outside the {w}x{h} image")
    depth = without_arm(frame, (x0, y0, x1, y1), arm, cfg.arm_pad) if arm else frame.depth
    patch = depth[y0:y1, x0:x1]
    valid = np.isfinite(patch) & (patch > 0)
    if not valid.any():
        raise FitRefused(f"box {tuple(det.box)} has no valid depth")
    # Depth layer of the box center (the middle half of the box).
    cy0, cy1 = y0 + (y1 - y0) // 4, y1 - (y1 - y0) // 4
    cx0, cx1 = x0 + (x1 - x0) // 4, x1 - (x1 - x0) // 4
    center = depth[cy0:cy1, cx0:cx1]
    center = center[np.isfinite(center) & (center > 0)]
    if center.size == 0:
        raise FitRefused(f"box {tuple(det.box)} has no valid depth near its center")
    d0 = float(np.median(center))
    layer = depth.copy()
    layer[~(np.abs(layer - d0) <= cfg.depth_band)] = 0.0
    pts = back_project(layer, frame.intrinsics, frame.extrinsics, (x0, y0, x1, y1))
    n_raw = int(valid.sum())
    z = pts[:, 2] - cfg.table_z
    r = np.linalg.norm(pts[:, :2], axis=1)
    pts = pts[(z >= cfg.min_height) & (z <= cfg.max_height) & (r <= cfg.max_radius)]
    if len(pts):
        med = np.median(pts, axis=0)
        dist = np.linalg.norm(pts - med, axis=1)
        mad = np.median(np.abs(dist - np.median(dist))) + 1e-6
        pts = pts[dist <= np.median(dist) + cfg.mad_k * 1.4826 * mad]
    return pts, n_raw


def voxel_filter(points: np.ndarray, voxel: float, min_points: int) -> np.ndarray:
    """Centroids of voxels holding at least `min_points` points."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, inverse, points)
    keep = counts >= min_points
    return sums[keep] / counts[keep, None]


def fit_hazard(
    views: Sequence[tuple[RGBDFrame, Detection]],
    config: FitConfig | None = None,
    arm: Sequence[Ellipsoid] = (),
) -> HazardFit:
    """Fuse every (frame, selected detection) view into one MVEE hazard ellipsoid; `arm`: the
    guard ellipsoids at the frames' joint state, whose pixels are left out."""
    cfg = config or FitConfig()
    if not views:
        raise FitRefused("no view with a detection to fit")
    clouds, n_raw = [], 0
    for frame, det in views:
        pts, raw = _view_points(frame, det, cfg, arm)
        clouds.append(pts)
        n_raw += raw
    fused = np.vstack(clouds)
    pts = voxel_filter(fused, cfg.voxel, cfg.min_voxel_points)
    if len(pts) < cfg.min_points:
        raise FitRefused(
            f"only {len(pts)} points survive the filters (need {cfg.min_points}; {n_raw} valid depth pixels)"
        )
    completion = 0.0
    if cfg.complete_back and len(views) == 1:
        before = fit_mvee(pts, min_semi_axis=0.005).ellipsoid.center
        pts = complete_back_half(pts, views[0][0].extrinsics.translation)
        ell = fit_mvee(pts, min_semi_axis=0.005).ellipsoid
        completion = float(np.linalg.norm(ell.center - before))
    else:
        ell = fit_mvee(pts, min_semi_axis=0.005).ellipsoid
    return HazardFit(ell, len(pts), n_raw, float(len(fused)) / max(n_raw, 1), len(views), completion)


def nearest_fit(
    frame: RGBDFrame, detections: Sequence[Detection], near: np.ndarray, arm: Sequence[Ellipsoid] = ()
) -> Ellipsoid | None:
    """The fit of the detection whose ellipsoid lies nearest to `near` (where a lost hazard was
    last tracked): reacquisition among several boxes, the arm's own pixels (`arm`, as in
    `fit_hazard`) left out. Boxes the fit refuses are skipped; None when none is left."""
    fits = []
    for det in detections:
        try:
            fits.append(fit_hazard([(frame, det)], arm=arm).ellipsoid)
        except FitRefused:
            continue
    if not fits:
        return None
    return min(fits, key=lambda e: float(np.linalg.norm(e.center - near)))


def complete_back_half(points: np.ndarray, camera_position: np.ndarray) -> np.ndarray:
    """The visible points plus their mirror images through the footprint's estimated vertical axis."""
    ray = np.mean(points[:, :2], axis=0) - np.asarray(camera_position, dtype=float)[:2]
    ray /= np.linalg.norm(ray)
    across = np.array([-ray[1], ray[0]])
    along_s = points[:, :2] @ ray
    across_s = points[:, :2] @ across
    lo, hi = np.percentile(across_s, (2, 98))
    half_width = 0.5 * float(hi - lo)
    axis_s = float(np.percentile(along_s, 2)) + half_width
    mirrored = points.copy()
    mirrored[:, :2] += (2.0 * (axis_s - along_s))[:, None] * ray
    return np.vstack((points, mirrored))
