"""Simulated RGB-D camera behind the `RGBDCamera` interface (MuJoCo offscreen rendering).

Depth is rendered in metres along the optical axis and is registered to color by construction.
`read_segmentation()` gives per-pixel geom ids: the simulator's oracle detector uses it.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import mujoco
import numpy as np

from hardware.camera import Extrinsics, Intrinsics, RGBDCamera, RGBDFrame

_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up


class CameraWorld(Protocol):
    """What the camera reads of a world: its MuJoCo model and data, and the simulated time (a
    `SimWorld`, or the render process's copy of its state)."""

    model: Any
    data: Any

    @property
    def time(self) -> float: ...


class SimRGBDCamera(RGBDCamera):
    def __init__(self, world: CameraWorld, camera: str = "external") -> None:
        self.world = world
        self.camera = camera
        self.name = f"sim-{camera}"
        m = world.model
        self.cam_id = m.camera(camera).id
        self.width, self.height = int(m.vis.global_.offwidth), int(m.vis.global_.offheight)
        fy = 0.5 * self.height / math.tan(math.radians(m.cam_fovy[self.cam_id]) / 2)
        self.intrinsics = Intrinsics(
            fy, fy, (self.width - 1) / 2, (self.height - 1) / 2, self.width, self.height
        )
        self._renderer: mujoco.Renderer | None = None

    @property
    def is_connected(self) -> bool:
        return self._renderer is not None

    def connect(self) -> None:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.world.model, self.height, self.width)

    def disconnect(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def extrinsics(self) -> Extrinsics:
        d = self.world.data
        rot = d.cam_xmat[self.cam_id].reshape(3, 3) @ _MJ_TO_CV
        return Extrinsics(rot.copy(), d.cam_xpos[self.cam_id].copy())

    def _render(self, depth: bool = False, segmentation: bool = False) -> np.ndarray:
        if self._renderer is None:
            raise RuntimeError(f"{self.name} is not connected; call connect() first")
        r = self._renderer
        r.disable_depth_rendering()
        r.disable_segmentation_rendering()
        if depth:
            r.enable_depth_rendering()
        elif segmentation:
            r.enable_segmentation_rendering()
        r.update_scene(self.world.data, camera=self.camera)
        return r.render()

    def read(self) -> RGBDFrame:
        color = self._render().copy()
        depth = self._render(depth=True).astype(np.float32)
        depth[depth > 10.0] = 0.0  # nothing hit (beyond the far plane): no depth, as on a D455
        return RGBDFrame(color, depth, self.world.time, self.intrinsics, self.extrinsics())

    def read_color(self) -> np.ndarray:
        return self._render().copy()

    def read_depth(self) -> np.ndarray:
        depth = self._render(depth=True).astype(np.float32)
        depth[depth > 10.0] = 0.0
        return depth

    def read_segmentation(self) -> np.ndarray:
        """(H, W) geom id per pixel, -1 where nothing was hit."""
        return self._render(segmentation=True)[..., 0].copy()


class SegmentationRenderer:
    """The oracle's segmentation for a real-time episode: one renderer, made and used on one thread
    of its own.

    Making a MuJoCo renderer (its GL context) holds Python's interpreter lock throughout: about a
    quarter of a second with a software renderer. Made on the re-detection thread mid-episode, it
    stopped the 20 Hz loop that long at every re-detection (5 to 13 overruns in 480 steps of
    `edge-runtime run --device-map device_maps/sim-lerobot.yaml`). This one is made when the
    episode is set up, before the loop's clock starts, on the thread that then renders every
    segmentation asked of it (a GL context stays current on the thread that made it)."""

    def __init__(self, world: CameraWorld, camera: str = "external") -> None:
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="sim-segmentation")
        self._camera = SimRGBDCamera(world, camera)
        try:
            self._pool.submit(self._camera.connect).result()
        except BaseException:
            self._pool.shutdown(wait=True)
            raise

    def read_segmentation(self) -> np.ndarray:
        """(H, W) geom id per pixel, -1 where nothing was hit (rendered on this renderer's thread)."""
        return self._pool.submit(self._camera.read_segmentation).result()

    def close(self) -> None:
        try:
            self._pool.submit(self._camera.disconnect).result()
        finally:
            self._pool.shutdown(wait=True)
