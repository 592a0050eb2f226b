"""Simulated RGB-D camera behind the `RGBDCamera` interface (MuJoCo offscreen rendering).

Depth is rendered in metres along the optical axis and is registered to color by construction.
`read_segmentation()` gives per-pixel geom ids: the simulator's oracle detector uses it.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from hardware.camera import Extrinsics, Intrinsics, RGBDCamera, RGBDFrame

from .world import SimWorld

_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up


class SimRGBDCamera(RGBDCamera):
    def __init__(self, world: SimWorld, camera: str = "external") -> None:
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


class StreamingSimCamera(RGBDCamera):
    """A simulated camera with its own frame rate, like a real one: a thread renders the latest
    published sim state into frames while the control loop steps physics. The loop calls
    `publish()` after each step and `read()` returns the newest frame (it never waits on a render,
    except for the very first frame)."""

    def __init__(self, world: SimWorld, camera: str = "external", fps: float | None = None) -> None:
        import threading

        self.world = world
        self.min_interval = 0.0 if not fps else 1.0 / fps  # sim seconds between rendered frames
        self._last_t = -1e9
        self._snapshot = mujoco.MjData(world.model)
        self._cam = SimRGBDCamera(world, camera)
        self._cam.world = _SnapshotWorld(world.model, self._snapshot)
        self.name = f"sim-stream-{camera}"
        self.intrinsics = self._cam.intrinsics
        self._lock = threading.Lock()
        self._state: tuple | None = None
        self._frame: RGBDFrame | None = None
        self._new_state = threading.Event()
        self._first = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0
        self.error: str | None = None

    @property
    def is_connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def connect(self) -> None:
        import threading

        self.publish()
        self._thread = threading.Thread(target=self._serve, name=self.name, daemon=True)
        self._thread.start()

    def publish(self) -> None:
        d = self.world.data
        if d.time - self._last_t < self.min_interval - 1e-9:
            return
        self._last_t = d.time
        with self._lock:
            self._state = (d.qpos.copy(), d.time)
        self._new_state.set()

    def _serve(self) -> None:
        try:
            self._cam.connect()  # the GL context belongs to this thread
            while not self._stop.is_set():
                if not self._new_state.wait(0.1):
                    continue
                self._new_state.clear()
                with self._lock:
                    qpos, t = self._state
                self._snapshot.qpos[:] = qpos
                self._snapshot.time = t
                mujoco.mj_kinematics(self.world.model, self._snapshot)
                mujoco.mj_camlight(self.world.model, self._snapshot)
                frame = self._cam.read()
                with self._lock:
                    self._frame = frame
                self.frames += 1
                self._first.set()
        except Exception as exc:  # reported by read(); the loop then holds the hazard estimate
            self.error = f"{type(exc).__name__}: {exc}"
            self._first.set()
        finally:
            self._cam.disconnect()

    def read(self, timeout: float = 5.0) -> RGBDFrame:
        if not self._first.wait(timeout):
            raise TimeoutError(f"{self.name}: no frame within {timeout} s")
        if self.error is not None:
            raise RuntimeError(f"{self.name}: {self.error}")
        with self._lock:
            return self._frame

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None


class _SnapshotWorld:
    """What SimRGBDCamera needs of a world (model, data, time), backed by a state snapshot."""

    def __init__(self, model, data) -> None:
        self.model, self.data = model, data

    @property
    def time(self) -> float:
        return float(self.data.time)
