"""Episode recordings for the rerun viewer (`.rrd`), as lerobot users already view their data.

One recording holds every episode of a run under `episode_<i>/`: the camera (color every few
steps, depth and the pinhole at reset), the hazard ellipsoid (estimate and, in simulation, the
truth), the guarded ellipsoids, the policy's and the shield's commands per joint, and h per
barrier row, on two timelines: `step` (the control step) and `time` (seconds since the run began).

The loop only copies arrays into a bounded queue; a writer thread builds rerun's archetypes and
writes the file, so recording adds no serialization or I/O to the control step. When the writer
falls behind, a camera frame is dropped before anything else, and every drop is counted and
reported at `close()`.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_DONE = object()


@dataclass
class RecordingStats:
    steps: int = 0
    frames: int = 0
    dropped_steps: int = 0
    dropped_frames: int = 0
    errors: list[str] = field(default_factory=list)


def _quaternions(rotations: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices -> (K, 4) quaternions, xyzw (rerun's order)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotations).as_quat()


class EpisodeRecorder:
    """Writes episodes to one `.rrd` file; needs the `rerun` extra (rerun-sdk)."""

    def __init__(
        self,
        path: str | Path,
        frame_every: int = 5,
        queue_size: int = 1024,
        application_id: str = "edge-runtime",
    ) -> None:
        import rerun as rr

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.frame_every = max(1, int(frame_every))
        self.stats = RecordingStats()
        self._rr = rr
        self._rec = rr.RecordingStream(application_id)
        self._rec.save(str(self.path))
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._started = time.monotonic()
        self._prefix = "episode_0"
        self._thread = threading.Thread(target=self._drain, name="recording-writer", daemon=True)
        self._thread.start()

    # -- the loop's side: copies into the queue, never blocking -----------------------------

    def _put(self, item: tuple, frame: bool = False) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            if frame:
                self.stats.dropped_frames += 1
            else:
                self.stats.dropped_steps += 1

    def start_episode(self, index: int, info: dict, row_names: tuple[str, ...], frame=None) -> None:
        """A new episode: its description, its barrier rows and the reset frame (if any)."""
        self._prefix = f"episode_{index}"
        self._put(("episode", self._prefix, dict(info), tuple(row_names)))
        if frame is not None:
            self._put(("reset_frame", self._prefix, frame), frame=True)

    def step(
        self,
        k: int,
        nominal,
        command,
        h,
        hazard=None,
        guards: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        truth=None,
        color: np.ndarray | None = None,
        state=None,
        corrected: bool = False,
        recovering: bool = False,
        held: bool = False,
    ) -> None:
        """One control step. `hazard` is an Ellipsoid (or None), `guards` (centers, rotations,
        semi-axes) of the guarded ellipsoids, `truth` the simulator's hazard position. The state and
        the flags are for datasets (`DatasetRecorder`); the shield's commands and h show them here."""
        t = time.monotonic() - self._started
        hz = (
            None
            if hazard is None
            else (hazard.center.copy(), hazard.rotation.copy(), hazard.semi_axes.copy())
        )
        self._put(
            (
                "step",
                self._prefix,
                k,
                t,
                None if nominal is None else np.array(nominal, dtype=float),
                np.array(command, dtype=float),
                None if h is None else np.array(h, dtype=float),
                hz,
                guards,
                None if truth is None else np.array(truth, dtype=float),
            )
        )
        if color is not None:
            self._put(("frame", self._prefix, k, t, color.copy()), frame=True)

    def end_episode(self, outcome: dict) -> None:
        self._put(("outcome", self._prefix, dict(outcome)))

    def close(self) -> RecordingStats:
        """Write what is queued, close the file, and say what was dropped."""
        self._queue.put(_DONE)
        self._thread.join(timeout=60.0)
        self._rec.flush()
        self._rec.disconnect()
        return self.stats

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the writer thread ---------------------------------------------------------------

    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is _DONE:
                return
            try:
                getattr(self, "_write_" + item[0])(*item[1:])
            except Exception as exc:  # one bad item must not end the recording
                if len(self.stats.errors) < 20:
                    self.stats.errors.append(f"{item[0]}: {type(exc).__name__}: {exc}")

    def _write_episode(self, prefix: str, info: dict, row_names: tuple[str, ...]) -> None:
        rr = self._rr
        self._row_names = row_names
        text = "\n".join(f"{k}: {v}" for k, v in info.items())
        self._rec.log(f"{prefix}/description", rr.TextDocument(text), static=True)

    def _write_reset_frame(self, prefix: str, frame) -> None:
        rr, rec = self._rr, self._rec
        intr, extr = frame.intrinsics, frame.extrinsics
        rec.log(
            f"{prefix}/world/camera",
            rr.Transform3D(translation=extr.translation, mat3x3=extr.rotation),
            static=True,
        )
        rec.log(
            f"{prefix}/world/camera/image",
            rr.Pinhole(
                focal_length=[intr.fx, intr.fy],
                principal_point=[intr.cx, intr.cy],
                width=intr.width,
                height=intr.height,
            ),
            static=True,
        )
        rec.set_time("step", sequence=0)
        rec.log(f"{prefix}/world/camera/image/rgb", rr.Image(frame.color).compress(jpeg_quality=85))
        rec.log(f"{prefix}/world/camera/image/depth", rr.DepthImage(frame.depth, meter=1.0))
        self.stats.frames += 1

    def _write_step(self, prefix, k, t, nominal, command, h, hazard, guards, truth) -> None:
        rr, rec = self._rr, self._rec
        rec.set_time("step", sequence=k)
        rec.set_time("time", duration=t)
        for j, value in enumerate(command):
            rec.log(f"{prefix}/command/shield/joint{j}", rr.Scalars(value))
        if nominal is not None:
            for j, value in enumerate(nominal):
                rec.log(f"{prefix}/command/policy/joint{j}", rr.Scalars(value))
        if h is not None:
            names = getattr(self, "_row_names", ())
            for i, value in enumerate(h):
                name = names[i] if i < len(names) else f"row{i}"
                rec.log(f"{prefix}/h/{name}", rr.Scalars(value))
        if hazard is not None:
            center, rotation, axes = hazard
            rec.log(
                f"{prefix}/world/hazard/estimate",
                rr.Ellipsoids3D(
                    centers=[center],
                    half_sizes=[axes],
                    quaternions=_quaternions(rotation[None]),
                    colors=[(220, 60, 40)],
                ),
            )
        if truth is not None:
            rec.log(f"{prefix}/world/hazard/true", rr.Points3D([truth], radii=0.006, colors=[(30, 30, 30)]))
        if guards is not None:
            centers, rotations, axes = guards
            rec.log(
                f"{prefix}/world/guards",
                rr.Ellipsoids3D(
                    centers=centers,
                    half_sizes=axes,
                    quaternions=_quaternions(rotations),
                    labels=list(getattr(self, "_row_names", ()))[: len(centers)] or None,
                    colors=[(40, 110, 200)],
                ),
            )
        self.stats.steps += 1

    def _write_frame(self, prefix: str, k: int, t: float, color: np.ndarray) -> None:
        rr, rec = self._rr, self._rec
        rec.set_time("step", sequence=k)
        rec.set_time("time", duration=t)
        rec.log(f"{prefix}/world/camera/image/rgb", rr.Image(color).compress(jpeg_quality=85))
        self.stats.frames += 1

    def _write_outcome(self, prefix: str, outcome: dict) -> None:
        def shown(v) -> bool:  # scalars, and short lists of numbers (the planner's per-plan figures)
            if isinstance(v, list):
                return len(v) <= 50 and all(isinstance(x, (int, float)) for x in v)
            return not isinstance(v, dict)

        text = "\n".join(
            f"{k}: {[round(x, 3) for x in v] if isinstance(v, list) else v}"
            for k, v in outcome.items()
            if shown(v)
        )
        self._rec.log(f"{prefix}/outcome", self._rr.TextDocument(text), static=True)
