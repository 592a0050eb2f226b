"""The simulated camera as a stream of its own: a child process renders, the loop only publishes.

Software rendering takes ~75 ms of CPU per RGB-D frame here. Rendered on a thread of the loop's
process, it holds the interpreter between GL calls and shares the loop's caches; in a process of
its own it is scheduled like a real camera's driver. The loop process does only loop work:

- `publish()` (after each physics step, at most at the camera's frame rate) writes the arm and
  hazard state into a shared-memory block;
- the renderer polls that block every 2 ms, rebuilds the same scene from its `SceneSpec`, renders
  the newest state into one of three frame slots (never the latest nor the one being read) and
  marks it the latest;
- `read()` copies the latest slot out (about 2 MB, well under a millisecond). The frame's
  `timestamp` is the simulated time of the state it shows, and `last_render_ms` is what the render
  took.

Nothing blocks across the two processes: each region has one writer and a sequence number (odd
while it is written), and a reader retries when the number moved under it. So a renderer that is
killed mid-frame cannot hang the loop; `read()` then raises `CameraStopped` (the loop ends safely,
as when a real camera stops). The renderer exits by itself when the loop's process is gone.
The child is started with multiprocessing's spawn, so a script that starts a simulated episode
must keep its top level behind `if __name__ == "__main__":` (the commands do).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from multiprocessing import shared_memory
from typing import Any

import numpy as np

from hardware.camera import CameraStopped, Extrinsics, RGBDCamera, RGBDFrame

from .world import SimWorld

SLOTS = 3
_HEADER = 16  # per slot: [slot seq, sim time, render ms, rotation (9), position (3), state seq]
_POLL_S = 0.002
# The renderer stands in for a camera's own hardware, so it takes one core at most: Mesa's llvmpipe
# rasterizes in the calling thread (0 extra threads; by default it starts one per core, and those
# preempt the loop for milliseconds), a little below the loop's priority. About 110 ms a frame
# here, well inside the 250 ms between the tracker's frames.
RENDER_THREADS = 0
RENDER_NICE = 5


def _layout(nq: int, height: int, width: int) -> dict[str, tuple[int, int]]:
    """(offset, bytes) of each region of the one shared block."""
    regions = {"state": 8 * (2 + nq), "control": 8 * 4, "header": 8 * _HEADER * SLOTS}
    regions["color"] = SLOTS * height * width * 3
    regions["depth"] = SLOTS * height * width * 4
    out, at = {}, 0
    for name, size in regions.items():
        at = (at + 63) // 64 * 64
        out[name] = (at, size)
        at += size
    out["total"] = (0, at)
    return out


class _Views:
    """Numpy views of the shared block: state [seq, time, qpos...], control [latest slot,
    slot being read, frames rendered, stop], per-slot headers, colors and depths."""

    def __init__(self, buf, nq: int, height: int, width: int) -> None:
        lay = _layout(nq, height, width)

        def view(name, dtype, shape):
            off, _ = lay[name]
            return np.ndarray(shape, dtype=dtype, buffer=buf, offset=off)

        self.state = view("state", np.float64, (2 + nq,))
        self.control = view("control", np.int64, (4,))
        self.header = view("header", np.float64, (SLOTS, _HEADER))
        self.color = view("color", np.uint8, (SLOTS, height, width, 3))
        self.depth = view("depth", np.float32, (SLOTS, height, width))


def _quiet_renderer() -> None:
    """The renderer's process settings, before any GL context exists."""
    os.environ["LP_NUM_THREADS"] = str(RENDER_THREADS)  # read when the GL context is created
    try:
        os.nice(RENDER_NICE)
    except OSError:
        pass


def _serve(scene, camera: str, shm_name: str, nq: int, height: int, width: int, errors) -> None:
    """A camera's own renderer process: one episode's scene, then exit."""
    _quiet_renderer()
    _render_episode(scene, camera, shm_name, nq, height, width, errors, os.getppid())


def _serve_run(jobs, errors, warm) -> None:
    """The run's renderer process (`RenderServer`): one episode's scene after another, as jobs
    arrive; the mesh cache and the imports are warm from the start."""
    _quiet_renderer()
    import queue

    from .scene import build_model

    parent = os.getppid()
    if warm is not None:
        build_model(warm)  # MuJoCo keeps the processed meshes: every later scene compiles in ~0.3 s
    while os.getppid() == parent:
        try:
            job = jobs.get(timeout=0.2)
        except queue.Empty:
            continue
        if job is None:
            return
        scene, camera, shm_name, nq, height, width = job
        _render_episode(scene, camera, shm_name, nq, height, width, errors, parent)


def _render_episode(scene, camera, shm_name, nq, height, width, errors, parent) -> None:
    """Render the newest published state of `scene` into the shared block until the camera is
    disconnected (control[3] set), then acknowledge (control[3] = 2) and let go of the block."""
    import mujoco

    from .camera import SimRGBDCamera
    from .scene import build_model

    try:
        shm = shared_memory.SharedMemory(name=shm_name)
    except FileNotFoundError:
        return  # the camera was disconnected (its block unlinked) before this job began
    views = _Views(shm.buf, nq, height, width)
    cam = None
    try:
        if views.control[3] != 0:
            return  # disconnected while the job waited: no model, no renderer for it
        model = build_model(scene)
        data = mujoco.MjData(model)
        cam = SimRGBDCamera(_StateWorld(model, data), camera)
        cam.connect()
        seen = 0.0
        qpos = np.empty(nq)
        while views.control[3] == 0 and os.getppid() == parent:
            s1 = views.state[0]
            if s1 == seen or int(s1) % 2:
                time.sleep(_POLL_S)
                continue
            sim_time = views.state[1]
            qpos[:] = views.state[2:]
            if views.state[0] != s1:
                continue  # the loop wrote a newer state meanwhile: take that one
            seen = s1
            data.time, data.qpos[:] = sim_time, qpos
            latest, reading = int(views.control[0]), int(views.control[1])
            slot = next(k for k in range(SLOTS) if k not in (latest, reading))
            t0 = time.perf_counter()
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            frame = cam.read()
            header = views.header[slot]
            header[0] += 1  # odd: being written
            views.color[slot] = frame.color
            views.depth[slot] = frame.depth
            header[1], header[2] = frame.timestamp, (time.perf_counter() - t0) * 1e3
            header[3:12] = frame.extrinsics.rotation.ravel()
            header[12:15] = frame.extrinsics.translation
            header[15] = s1
            header[0] += 1
            views.control[0] = slot
            views.control[2] += 1
    except Exception as exc:  # reported by the parent's read(); the process then exits
        errors.put(f"{type(exc).__name__}: {exc}")
        raise SystemExit(1) from None
    finally:
        if cam is not None:
            cam.disconnect()
        views.control[3] = 2  # done with this block
        views = header = None  # type: ignore[assignment]  # the block closes only once no view holds it
        try:
            shm.close()
        except BufferError:  # a view still alive at exit: the OS frees the mapping with the process
            pass


class RenderServer:
    """One render process for a whole run, started before the first episode needs it. A fresh
    interpreter, MuJoCo's mesh processing and the imports take seconds here; paid once, while the
    first scene is made, instead of at every episode's first frame. Each `ProcessSimCamera` given
    this server hands it its scene as a job; a server that died is started again by the next one."""

    def __init__(self, warm=None) -> None:
        self.warm = warm  # a SceneSpec whose model is compiled at start (the arm's meshes)
        self._ctx = mp.get_context("spawn")
        self._proc: Any = None  # the render process once started
        self._jobs: Any = None  # its job queue
        self.errors: Any = None  # its error queue

    @property
    def process(self):
        return self._proc

    def start(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            return
        self.close()
        self._jobs, self.errors = self._ctx.Queue(), self._ctx.Queue()
        args = (self._jobs, self.errors, self.warm)
        self._proc = self._ctx.Process(target=_serve_run, args=args, name="sim-render-server", daemon=True)
        self._proc.start()

    def submit(self, job: tuple) -> None:
        self.start()
        self._jobs.put(job)

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.is_alive():
            self._jobs.put(None)
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5.0)
        for q in (self._jobs, self.errors):
            q.close()

    def __enter__(self) -> RenderServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ProcessSimCamera(RGBDCamera):
    """A simulated RGB-D camera rendered in a child process at `fps` (simulated seconds)."""

    def __init__(
        self,
        world: SimWorld,
        camera: str = "external",
        fps: float | None = None,
        server: RenderServer | None = None,
    ) -> None:
        """`server`: render in the run's render process (a job per connect) instead of a process
        of this camera's own."""
        from .camera import SimRGBDCamera

        self.server = server
        self.world = world
        self.camera = camera
        self.name = f"sim-process-{camera}"
        self.min_interval = 0.0 if not fps else 1.0 / fps
        probe = SimRGBDCamera(world, camera)  # intrinsics only: no renderer in this process
        self.intrinsics = probe.intrinsics
        self.height, self.width = probe.height, probe.width
        self._nq = world.model.nq
        self._last_t = -1e9
        self._shm: shared_memory.SharedMemory | None = None
        self._views: _Views | None = None
        self._proc: Any = None
        self.last_render_ms = float("nan")

    @property
    def is_connected(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def frames(self) -> int:
        return 0 if self._views is None else int(self._views.control[2])

    def connect(self) -> None:
        if self._proc is not None:
            return
        ctx = mp.get_context("spawn")  # a fresh interpreter: no copy of the loop's threads or GL state
        size = _layout(self._nq, self.height, self.width)["total"][1]
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._views = _Views(self._shm.buf, self._nq, self.height, self.width)
        self._views.control[:] = (-1, -1, 0, 0)
        if self.server is not None:
            job = (self.world.scene, self.camera, self._shm.name, self._nq, self.height, self.width)
            self.server.submit(job)
            self._proc, self._errors = self.server.process, self.server.errors
            self.publish(force=True)
            return
        self._errors = ctx.Queue()
        self._proc = ctx.Process(
            target=_serve,
            args=(
                self.world.scene,
                self.camera,
                self._shm.name,
                self._nq,
                self.height,
                self.width,
                self._errors,
            ),
            name=self.name,
            daemon=True,
        )
        self._proc.start()
        self.publish(force=True)

    def publish(self, force: bool = False) -> None:
        """Hand the current simulated state to the renderer (at most once per frame interval)."""
        views = self._views
        if views is None:
            return
        d = self.world.data
        if not force and d.time - self._last_t < self.min_interval - 1e-9:
            return
        self._last_t = d.time
        views.state[0] += 1  # odd: being written
        views.state[1] = d.time
        views.state[2:] = d.qpos
        views.state[0] += 1

    def _failure(self) -> str:
        try:
            return self._errors.get_nowait()
        except Exception:
            code = self._proc.exitcode if self._proc is not None else None
            return f"the render process exited (code {code})"

    def read(self, timeout: float = 60.0) -> RGBDFrame:
        """The newest rendered frame. Only the first one is waited for, up to `timeout`: it comes
        after a fresh interpreter has started, compiled the model and made its GL context, which
        takes seconds, and on a starved machine much longer. A renderer that died is said at once."""
        views = self._views
        if views is None or self._proc is None:
            raise CameraStopped(f"{self.name} is not connected; call connect() first")
        deadline = time.monotonic() + timeout
        while views.control[0] < 0:
            if not self._proc.is_alive():
                raise CameraStopped(f"{self.name}: {self._failure()}")
            if time.monotonic() > deadline:
                raise CameraStopped(f"{self.name}: no frame within {timeout} s")
            time.sleep(0.005)
        if not self._proc.is_alive():
            raise CameraStopped(f"{self.name}: {self._failure()}")
        for _ in range(SLOTS + 1):
            slot = int(views.control[0])
            views.control[1] = slot  # a hint: the renderer writes elsewhere while this is copied
            before = views.header[slot, 0]
            color = views.color[slot].copy()
            depth = views.depth[slot].copy()
            h = views.header[slot].copy()
            if int(before) % 2 == 0 and h[0] == before:
                break
        else:
            raise CameraStopped(f"{self.name}: no consistent frame in {SLOTS + 1} tries")
        views.control[1] = -1
        self.last_render_ms = float(h[2])
        extr = Extrinsics(h[3:12].reshape(3, 3), h[12:15].copy())
        return RGBDFrame(color, depth, float(h[1]), self.intrinsics, extr)

    def disconnect(self) -> None:
        proc, self._proc = self._proc, None
        views = self._views
        if proc is not None and views is not None and self.server is not None:
            views.control[3] = 1  # the server ends this episode and acknowledges
            deadline = time.monotonic() + 5.0
            while views.control[3] != 2 and proc.is_alive() and time.monotonic() < deadline:
                time.sleep(0.005)
        elif proc is not None and views is not None:
            views.control[3] = 1
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5.0)
            self._errors.close()
        if self._shm is not None:
            self._views = None
            self._shm.close()
            self._shm.unlink()
            self._shm = None


class _StateWorld:
    """What SimRGBDCamera reads of a world (model, data, time), over the renderer's own state."""

    def __init__(self, model, data) -> None:
        self.model, self.data = model, data

    @property
    def time(self) -> float:
        return float(self.data.time)
