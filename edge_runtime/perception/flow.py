"""Optical-flow transport of the hazard ellipsoid's center, in the fixed external camera.

At reset the fitted center p0 is projected to pixel uv0. A grid of pixels near uv0 whose depth
agrees with the depth at uv0 becomes the seeds. Every measurement then:
1. runs pyramidal Lucas-Kanade forward and backward on the surviving points, by default on a
   region of interest around them (`use_roi`), or on the full frame;
2. keeps the points that pass the forward-backward check and whose depth stays consistent;
3. takes the median displacement of each point from its seed as the image translation d;
4. intersects the camera ray through uv0 + d with the horizontal plane through p0 (point c);
5. moves the center with the anchored update p = p0 + (c - c0), where c0 is the reset ray's
   intersection; the reset orientation and semi-axes are kept.

Two gates guard step 5: a bound on the center's motion per measurement, and the normalized
correlation of the patch at the new pixel against the reset appearance or, for a hazard that
turns and no longer looks like it did at reset, against the last accepted appearance. When either
fires, the last accepted center, its points and its frame are held, and a bounded template
search around it runs (wider the longer the
hazard has been lost, as far as it can have moved at the gate's speed); a match above the
correlation threshold, whose depth is where the hazard's surface would be (not in front of it,
as an occluding arm is), re-seeds the tracker there. The center's velocity (smoothed finite
differences of accepted centers) feeds the shield's optional hazard-velocity term.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from hardware.camera import RGBDFrame

from ..shield import Ellipsoid
from .geometry import project, ray_plane


@dataclass(frozen=True)
class FlowConfig:
    grid: int = 5
    grid_step: int = 5  # pixels between seeds
    depth_tol: float = 0.02  # seed depth vs the depth at the projected center (m)
    fb_tol: float = 1.0  # forward-backward error (px)
    depth_jump: float = 0.04  # a point's depth change per measurement (m)
    min_points: int = 5
    max_speed: float = 0.15  # m/s: the displacement gate is max_speed * elapsed time
    min_step: float = 0.02  # m: the gate never goes below this
    ncc_min: float = 0.3  # appearance gate on tracked measurements (scale and light drift)
    recent_ncc_min: float = 0.5  # ... or this against the last accepted appearance (a turning hazard)
    search_ncc_min: float = 0.6  # a template-search match must be surer than that to re-seed
    template_half: int = 12  # px
    search_half: int = 60  # px
    search_max: int = 320  # px: the widest the search grows for a hazard lost for long
    roi_margin: int = 40  # px
    use_roi: bool = True
    lk_window: int = 21
    lk_levels: int = 3
    velocity_alpha: float = 0.5


@dataclass(frozen=True)
class TrackResult:
    center: np.ndarray
    accepted: bool
    reason: str  # "tracked", "reseeded", or why the measurement was rejected
    velocity: np.ndarray
    n_points: int
    ms: float


def _gray(color: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(np.float32) - a.mean()
    b = b.astype(np.float32) - b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 1e-6 else 0.0


class FlowTracker:
    def __init__(self, config: FlowConfig | None = None) -> None:
        self.config = config or FlowConfig()
        self.reference: Ellipsoid | None = None

    # -- reset -----------------------------------------------------------------

    def reset(self, frame: RGBDFrame, ellipsoid: Ellipsoid) -> int:
        """Start tracking `ellipsoid` (the reset fit); returns the number of seeds. A fit the
        tracker cannot start from raises ValueError and leaves it tracking what it tracked (a
        refused re-detection must not leave a half-started tracker behind)."""
        before = dict(self.__dict__)  # every attribute is rebound, never changed in place
        try:
            return self._start(frame, ellipsoid)
        except ValueError:
            self.__dict__.clear()
            self.__dict__.update(before)
            raise

    def adopt(self, other: FlowTracker) -> None:
        """Take over the state of a tracker of the same config restarted and carried elsewhere (on
        the detection thread): those who hold this tracker keep holding the one that tracks."""
        if other.config != self.config:
            raise ValueError("a tracker can only adopt the state of one with the same config")
        self.__dict__.update(other.__dict__)

    def _start(self, frame: RGBDFrame, ellipsoid: Ellipsoid) -> int:
        cfg = self.config
        self.reference = ellipsoid
        self.intr, self.ext = frame.intrinsics, frame.extrinsics
        self.p0 = ellipsoid.center.copy()
        uv, z = project(self.p0, self.intr, self.ext)
        if z[0] <= 0:
            raise ValueError("the hazard is behind the camera")
        self.uv0 = uv[0]
        self.c0 = ray_plane(self.uv0, self.intr, self.ext, self.p0[2])
        gray = _gray(frame.color)
        template = self._patch(gray, self.uv0)
        if template is None:
            raise ValueError(f"projected hazard center {self.uv0.round(1)} is outside the image")
        self.template = template
        n = self._seed(frame.depth, self.uv0)
        if n < cfg.min_points:
            raise ValueError(f"only {n} seed pixels agree with the center depth (need {cfg.min_points})")
        # How much nearer the camera the visible surface is than the center: a re-seed must find
        # the surface there, not something in front of it (the arm, when it occludes the hazard).
        self.surface_offset = float(np.median(self.depths)) - float(z[0])
        # The seeds must lie on the hazard's own near side: between its front along the optical
        # axis and its center. A fit whose center pixel shows an arm link in front of the hazard,
        # or the table behind a fit that missed, would track that instead and call it the hazard.
        front = float(np.linalg.norm(ellipsoid.semi_axes * (ellipsoid.rotation.T @ self.ext.rotation[:, 2])))
        if not -front - cfg.depth_tol <= self.surface_offset <= cfg.depth_tol:
            where = "in front of" if self.surface_offset < 0 else "behind"
            raise ValueError(
                f"the surface at the hazard's center pixel is {abs(self.surface_offset) * 1e3:.0f} mm "
                f"{where} its center (its near side is {front * 1e3:.0f} mm deep): not the hazard"
            )
        self.prev = gray
        self.recent = self.template
        self.center = self.p0.copy()
        self.last_uv = self.uv0.copy()
        self.t_last = frame.timestamp
        self.velocity = np.zeros(3)
        return n

    def _patch(self, gray: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
        h = self.config.template_half
        x, y = round(uv[0]), round(uv[1])
        if x - h < 0 or y - h < 0 or x + h + 1 > gray.shape[1] or y + h + 1 > gray.shape[0]:
            return None
        return gray[y - h : y + h + 1, x - h : x + h + 1].copy()

    def _seed(self, depth: np.ndarray, uv: np.ndarray) -> int:
        """Grid seeds around uv; stored relative to the anchor so that the median displacement
        from the seeds equals uv - uv0 at this moment (re-seeding keeps the anchored update)."""
        cfg = self.config
        k = (cfg.grid - 1) / 2
        offs = (np.arange(cfg.grid) - k) * cfg.grid_step
        grid = np.array([[uv[0] + dx, uv[1] + dy] for dy in offs for dx in offs], dtype=np.float32)
        h, w = depth.shape
        inside = (grid[:, 0] >= 0) & (grid[:, 0] < w - 1) & (grid[:, 1] >= 0) & (grid[:, 1] < h - 1)
        grid = grid[inside]
        d_center = depth[round(uv[1]), round(uv[0])]
        d = depth[np.round(grid[:, 1]).astype(int), np.round(grid[:, 0]).astype(int)]
        ok = (d > 0) & (np.abs(d - d_center) <= cfg.depth_tol) if d_center > 0 else d > 0
        self.points = grid[ok].reshape(-1, 1, 2)
        self.depths = d[ok].astype(np.float32)
        self.seeds = self.points[:, 0, :] - (uv - self.uv0).astype(np.float32)
        return len(self.points)

    # -- update ----------------------------------------------------------------

    def _lk(self, prev: np.ndarray, cur: np.ndarray, pts: np.ndarray, reach_px: int = 0):
        """Forward and backward LK, on a region of interest around the points by default. The
        region reaches past the points by `roi_margin` plus `reach_px` (the gate in pixels at the
        hazard's depth), and never less than the coarsest pyramid level needs for
        one window: a fast hazard's points leave a fixed region, and a region a few windows wide
        has no coarse level to find a large motion on."""
        cfg = self.config
        win = (cfg.lk_window, cfg.lk_window)
        offset = np.zeros(2, dtype=np.float32)
        if cfg.use_roi:
            m = max(cfg.roi_margin + reach_px, (cfg.lk_window << cfg.lk_levels) // 2)
            x0 = max(int(pts[:, 0, 0].min()) - m, 0)
            y0 = max(int(pts[:, 0, 1].min()) - m, 0)
            x1 = min(int(pts[:, 0, 0].max()) + m, cur.shape[1])
            y1 = min(int(pts[:, 0, 1].max()) + m, cur.shape[0])
            prev, cur = prev[y0:y1, x0:x1], cur[y0:y1, x0:x1]
            offset = np.array([x0, y0], dtype=np.float32)
        local = pts - offset
        fwd, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, local, None, winSize=win, maxLevel=cfg.lk_levels)
        bwd, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, fwd, None, winSize=win, maxLevel=cfg.lk_levels)
        fb = np.linalg.norm((bwd - local)[:, 0, :], axis=1)
        good = (st1[:, 0] == 1) & (st2[:, 0] == 1) & (fb <= cfg.fb_tol)
        return fwd + offset, good

    def update(self, frame: RGBDFrame) -> TrackResult:
        """One measurement; never raises on bad data (a rejected measurement holds)."""
        t0 = time.perf_counter()
        cfg = self.config
        gray = _gray(frame.color)
        dt = max(frame.timestamp - self.t_last, 1e-3)
        gate = max(cfg.max_speed * dt, cfg.min_step)
        gate_px = self._pixels(gate)
        reason = "tracked"
        candidate = None
        n = 0
        if len(self.points) >= cfg.min_points:
            new, good = self._lk(self.prev, gray, self.points, gate_px)
            h, w = frame.depth.shape
            xy = np.round(new[:, 0, :]).astype(int)
            inside = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
            good &= inside
            d = np.zeros(len(xy), dtype=np.float32)
            d[inside] = frame.depth[xy[inside, 1], xy[inside, 0]]
            good &= (d > 0) & (np.abs(d - self.depths) <= cfg.depth_jump)
            n = int(good.sum())
            if n >= cfg.min_points:
                shift = np.median(new[good, 0, :] - self.seeds[good], axis=0)
                uv = self.uv0 + shift
                candidate = (uv, new[good], d[good], self.seeds[good])
            else:
                reason = f"lost: {n} points survive the checks"
        else:
            reason = "lost: too few points"
        if candidate is not None:
            uv, pts, depths, seeds = candidate
            center = self.p0 + (ray_plane(uv, self.intr, self.ext, self.p0[2]) - self.c0)
            patch = self._patch(gray, uv)
            score = _ncc(patch, self.template) if patch is not None else -1.0
            recent = _ncc(patch, self.recent) if patch is not None else -1.0
            if np.linalg.norm(center - self.center) > gate:
                reason = (
                    f"jump: {1e3 * np.linalg.norm(center - self.center):.0f} mm > {1e3 * gate:.0f} mm gate"
                )
            elif score < cfg.ncc_min and recent < cfg.recent_ncc_min:
                reason = (
                    f"appearance: NCC {score:.2f} < {cfg.ncc_min} to the reset view and "
                    f"{recent:.2f} < {cfg.recent_ncc_min} to the last accepted one"
                )
            else:
                self.points, self.depths, self.seeds = pts.reshape(-1, 1, 2), depths, seeds
                return self._accept(gray, frame, center, uv, reason, n, t0, dt)
        # A gate fired or the points were lost: hold, and search for the reset appearance.
        found = self._search(gray, gate_px)
        if found is not None:
            uv, score = found
            center = self.p0 + (ray_plane(uv, self.intr, self.ext, self.p0[2]) - self.c0)
            if np.linalg.norm(center - self.center) <= gate and self._surface_at(frame.depth, uv, center):
                n = self._seed(frame.depth, uv)
                if n >= cfg.min_points:
                    return self._accept(
                        gray, frame, center, uv, f"reseeded ({reason}; NCC {score:.2f})", n, t0, dt
                    )
        # The points stay where they were in the last accepted frame, and so does that frame: the
        # next measurement tracks from it, not from this one at positions the hazard has left.
        return TrackResult(
            self.center.copy(), False, reason, self.velocity.copy(), n, (time.perf_counter() - t0) * 1e3
        )

    def _accept(self, gray, frame, center, uv, reason, n, t0, dt) -> TrackResult:
        a = self.config.velocity_alpha
        self.velocity = (1 - a) * self.velocity + a * (center - self.center) / dt
        self.center, self.last_uv, self.prev, self.t_last = center, uv, gray, frame.timestamp
        patch = self._patch(gray, uv)
        if patch is not None:
            self.recent = patch
        return TrackResult(
            center.copy(), True, reason, self.velocity.copy(), n, (time.perf_counter() - t0) * 1e3
        )

    def _surface_at(self, depth: np.ndarray, uv: np.ndarray, center: np.ndarray) -> bool:
        """The depth at a template match is where the hazard's surface would be for that center."""
        x, y = round(uv[0]), round(uv[1])
        if not (0 <= x < depth.shape[1] and 0 <= y < depth.shape[0]):
            return False
        expected = float(project(center, self.intr, self.ext)[1][0]) + self.surface_offset
        return bool(depth[y, x] > 0 and abs(float(depth[y, x]) - expected) <= self.config.depth_jump)

    def _pixels(self, reach: float) -> int:
        """How many pixels `reach` metres span at the held center's depth."""
        depth = float(project(self.center, self.intr, self.ext)[1][0])
        return int(reach * max(self.intr.fx, self.intr.fy) / max(depth, 0.1))

    def _search(self, gray: np.ndarray, reach_px: int = 0) -> tuple[np.ndarray, float] | None:
        """Best match of the reset template near the last accepted pixel: within search_half
        pixels, widened by how far the hazard can have moved since (`reach_px`, the gate at its
        depth), and never past search_max."""
        cfg = self.config
        h, s = cfg.template_half, min(cfg.search_half + reach_px, cfg.search_max)
        x, y = round(self.last_uv[0]), round(self.last_uv[1])
        x0, y0 = max(x - s - h, 0), max(y - s - h, 0)
        x1, y1 = min(x + s + h + 1, gray.shape[1]), min(y + s + h + 1, gray.shape[0])
        window = gray[y0:y1, x0:x1]
        if window.shape[0] <= 2 * h + 1 or window.shape[1] <= 2 * h + 1:
            return None
        res = cv2.matchTemplate(window, self.template, cv2.TM_CCOEFF_NORMED)
        _, best, _, loc = cv2.minMaxLoc(res)
        if best < cfg.search_ncc_min:
            return None
        return np.array([x0 + loc[0] + h, y0 + loc[1] + h], dtype=float), float(best)

    def ellipsoid(self) -> Ellipsoid:
        """The transported hazard: the reset shape at the current center."""
        ref = self.reference
        if ref is None:
            raise RuntimeError("the flow tracker has not been reset on a fit")
        return Ellipsoid(self.center, ref.rotation, ref.semi_axes)
