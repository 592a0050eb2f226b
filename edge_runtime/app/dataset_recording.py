"""Shielded episodes as a lerobot dataset, written with lerobot's own `LeRobotDataset` (v3).

A shielded run is the data a user wants back: what the policy proposed, what the shield sent
instead, and why. Each control step is one frame:

- `observation.images.camera`: the external camera's color image (every step);
- `observation.state`: the measured joint positions, in degrees under lerobot's SO-101 keys
  (`shoulder_pan.pos`, ...), the units lerobot's SO-101 follower reports and the runtime's
  lerobot client sends, so a policy trained on the dataset runs under the shield as it is;
- `observation.environment_state` (with `goal="joints"`): the episode's goal joints in degrees
  (`goal_shoulder_pan.pos`, ...), or with `goal="error"` the goal minus the measured joints
  (`goal_error_shoulder_pan.pos`, ...), what a goal-conditioned policy is trained on
  (`scripts/train_sim_policy.py`);
- `action`: the joint target the shield sent, in degrees (what the arm did; what a policy learns from);
- `action.policy`: the target the policy proposed (NaN on steps with no policy target: a hold);
- `shield.h`: h per barrier row (guard x hazard), named by row (absent where no shield runs);
- `shield.intervened`, `shield.recovering`, `shield.held`: the shield changed the command, a
  stall recovery drove the arm, the step repeated the last safe command;
- `task`: the run's task string.

The loop only copies arrays into a bounded queue; a writer thread owns the dataset (lerobot and
torch are imported there, never on the control path). A dataset whose frames skip a step is
wrong at its fps, so when the writer falls behind, the episode it falls behind in is not saved:
it is discarded whole and counted (`RecordingStats.dropped_steps`, `episodes_discarded`).
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge_runtime.policy.lerobot_async import check_goal_input, goal_names

_DONE = object()


@dataclass
class DatasetStats:
    steps: int = 0  # frames written
    episodes: int = 0  # episodes saved
    dropped_steps: int = 0  # steps the writer could not take (queue full)
    episodes_discarded: int = 0  # episodes not saved because a step of theirs was dropped
    errors: list[str] = field(default_factory=list)


def dataset_features(
    joint_names: tuple[str, ...],
    row_names: tuple[str, ...],
    image_shape: tuple[int, int, int] | None,
    goal: str | None = None,
) -> dict:
    """lerobot's feature spec for a shielded run (shapes fixed for the whole dataset)."""
    n = len(joint_names)
    features: dict = {
        "observation.state": {"dtype": "float32", "shape": (n,), "names": list(joint_names)},
        "action": {"dtype": "float32", "shape": (n,), "names": list(joint_names)},
        "action.policy": {"dtype": "float32", "shape": (n,), "names": list(joint_names)},
        "shield.intervened": {"dtype": "bool", "shape": (1,), "names": None},
        "shield.recovering": {"dtype": "bool", "shape": (1,), "names": None},
        "shield.held": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if goal:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (n,),
            "names": goal_names(joint_names, goal),
        }
    if row_names:  # none where no shield runs (an unshielded run): lerobot has no 0-wide feature
        features["shield.h"] = {"dtype": "float32", "shape": (len(row_names),), "names": list(row_names)}
    if image_shape is not None:
        features["observation.images.camera"] = {
            "dtype": "image",
            "shape": tuple(image_shape),
            "names": ["height", "width", "channels"],
        }
    return features


def _degrees(values) -> np.ndarray:
    """Joint values in radians as lerobot's SO-101 records them: float32 degrees (a fresh array,
    the only one made: the loop's thread calls this for every vector it queues)."""
    return np.degrees(values, dtype=np.float32)


class DatasetRecorder:
    """Writes every episode of a run to one lerobot dataset at `root` (which must not exist yet).
    Needs lerobot 0.6 with its dataset dependencies (Python 3.12: `pip install 'lerobot[pi]==0.6.1'`)."""

    frame_every = 1  # a dataset frame per control step, image included

    def __init__(
        self,
        root: str | Path,
        fps: int,
        joint_names: tuple[str, ...],
        task: str,
        repo_id: str = "local/edge-runtime",
        robot_type: str = "so101_follower",
        queue_size: int = 512,
        with_images: bool = True,
        goal: str | None = None,
    ) -> None:
        """`goal`: write the environment state a goal-conditioned policy is trained on, from
        `start_episode`'s `info["q_goal"]` (radians): the goal's joints ("joints"), or the goal
        minus the measured joints at each step ("error")."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: F401  a missing one: extras

        self.root = Path(root)
        if self.root.exists():
            raise FileExistsError(f"dataset directory {self.root} exists already; lerobot writes a new one")
        if not task.strip():
            raise ValueError("a dataset needs a task string (policy.options.task in the device map)")
        self.fps, self.joint_names, self.task = int(fps), tuple(joint_names), task
        self.repo_id, self.robot_type, self.with_images = repo_id, robot_type, with_images
        if goal is not None:
            check_goal_input(goal, "DatasetRecorder")
        self.goal = goal
        self.stats = DatasetStats()
        # Steps take a slot of `queue_size` (released once written); the episode's start and end
        # always go in, so that a full queue never blocks the loop and an end is never lost.
        self._queue: queue.Queue = queue.Queue()
        self._slots = threading.Semaphore(queue_size)
        self._dropped_in_episode = False
        self._dataset: Any = None  # lerobot's LeRobotDataset, made at the first step
        self._image_shape: tuple | None = None
        self._thread = threading.Thread(target=self._drain, name="dataset-writer", daemon=True)
        self._thread.start()

    # -- the loop's side: copies into the queue, never blocking -----------------------------

    def _put_step(self, item: tuple) -> None:
        if self._dropped_in_episode or not self._slots.acquire(blocking=False):
            self.stats.dropped_steps += 1
            self._dropped_in_episode = True  # the rest of this episode would have a gap: not saved
            return
        self._queue.put(item)

    def start_episode(self, index: int, info: dict, row_names: tuple[str, ...], frame=None) -> None:
        goal = None
        if self.goal is not None:
            if "q_goal" not in info or len(info["q_goal"]) != len(self.joint_names):
                raise ValueError(
                    f"a goal-conditioned dataset needs the episode's q_goal ({len(self.joint_names)} "
                    f"joints) in its info; got {info.get('q_goal')!r}"
                )
            goal = _degrees(info["q_goal"])
        self._dropped_in_episode = False
        self._queue.put(("episode", tuple(row_names), goal))

    def step(
        self,
        k: int,
        nominal,
        command,
        h,
        hazard=None,
        guards=None,
        truth=None,
        color: np.ndarray | None = None,
        state=None,
        corrected: bool = False,
        recovering: bool = False,
        held: bool = False,
    ) -> None:
        """One control step (the rerun recorder's arguments, plus the state and the flags). The
        image is queued as given, not copied on the control path: pass one nothing writes to
        afterwards (a camera's `read()` returns a fresh frame)."""
        n = len(self.joint_names)
        self._put_step(
            (
                "step",
                np.full(n, np.nan, np.float32) if state is None else _degrees(state),
                _degrees(command),
                np.full(n, np.nan, np.float32) if nominal is None else _degrees(nominal),
                None if h is None else np.asarray(h, np.float32).copy(),
                None if color is None or not self.with_images else color,
                (bool(corrected), bool(recovering), bool(held)),
            )
        )

    def end_episode(self, outcome: dict) -> None:
        self._queue.put(("end", self._dropped_in_episode))

    def flush(self) -> None:
        """Wait until the writer has taken everything queued so far (between episodes; it blocks,
        so never on the control path)."""
        self._queue.join()

    def close(self, timeout_s: float = 600.0) -> DatasetStats:
        """Save what is queued, finalize the dataset (lerobot's v3 files are complete only then)."""
        self._queue.put(_DONE)
        self._thread.join(timeout=timeout_s)
        if self._thread.is_alive():
            self.stats.errors.append(f"the writer did not finish within {timeout_s:.0f} s")
        return self.stats

    def __enter__(self) -> DatasetRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the writer thread ---------------------------------------------------------------

    def _drain(self) -> None:
        rows: tuple[str, ...] = ()
        goal: np.ndarray | None = None  # this episode's goal joints (degrees), with a goal
        failed = False  # a step of this episode could not be written
        while True:
            item = self._queue.get()
            if item is _DONE:
                try:
                    if self._dataset is not None:
                        self._dataset.finalize()
                except Exception as exc:
                    self.stats.errors.append(f"finalize: {exc!r}")
                return
            kind = item[0]
            try:
                if kind == "episode":
                    rows, goal, failed = item[1], item[2], False
                elif kind == "step":
                    if not failed:
                        self._write_step(rows, goal, *item[1:])
                elif kind == "end":
                    self._end_episode(lost=item[1] or failed)
            except Exception as exc:  # one bad step loses its episode, not the recording
                failed = True
                if len(self.stats.errors) < 20:
                    self.stats.errors.append(f"{kind}: {exc!r}")
            finally:
                if kind == "step":
                    self._slots.release()
                self._queue.task_done()

    def _open(self, rows: tuple[str, ...], color: np.ndarray | None) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        shape = None if color is None else (int(color.shape[0]), int(color.shape[1]), int(color.shape[2]))
        self._image_shape = shape
        self._dataset = LeRobotDataset.create(
            self.repo_id,
            self.fps,
            dataset_features(self.joint_names, rows, shape, self.goal),
            root=self.root,
            robot_type=self.robot_type,
            use_videos=False,
        )

    def _write_step(self, rows, goal, state, command, nominal, h, color, flags) -> None:
        if self._dataset is None:
            self._open(rows, color)
        if (color is None) != (self._image_shape is None):  # every frame has every feature
            raise ValueError("a step without the camera image in a dataset that has it (or the reverse)")
        frame = {
            "observation.state": state,
            "action": command,
            "action.policy": nominal,
            "shield.intervened": np.array([flags[0]]),
            "shield.recovering": np.array([flags[1]]),
            "shield.held": np.array([flags[2]]),
            "task": self.task,
        }
        if goal is not None:
            frame["observation.environment_state"] = goal - state if self.goal == "error" else goal
        if rows:
            frame["shield.h"] = np.full(len(rows), np.nan, np.float32) if h is None else h
        if color is not None:
            frame["observation.images.camera"] = color
        self._dataset.add_frame(frame)
        self.stats.steps += 1

    def _end_episode(self, lost: bool) -> None:
        ds = self._dataset
        if ds is None or not ds.has_pending_frames():
            self.stats.episodes_discarded += int(lost)
            return
        if lost:
            ds.clear_episode_buffer()
            self.stats.episodes_discarded += 1
            return
        ds.save_episode()
        self.stats.episodes += 1
