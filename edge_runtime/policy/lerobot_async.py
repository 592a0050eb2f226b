"""The policy on another machine, through lerobot's async inference (its gRPC `PolicyServer`).

The robot's side speaks lerobot's own protocol with lerobot's own stubs and message types
(`lerobot.transport`, `lerobot.async_inference.helpers`): `Ready`, then `SendPolicyInstructions`
with a `RemotePolicyConfig`, then per chunk `SendObservations` (a `TimedObservation`: joint state
in lerobot's keys and degrees, the camera frame, the task) and `GetActions` (a list of
`TimedAction`). The shield stays here and filters every action, whatever served it.

lerobot's payloads are pickles, and unpickling runs code. So the server must be trusted: this
side connects to loopback unless told otherwise (reach a GPU machine through an SSH tunnel or with
TLS credentials, `tls_ca`), and it unpickles the server's answers with an allowlist: lerobot's
`TimedAction`, torch's tensor rebuild, and tensor storage loaded with `torch.load(weights_only=True)`.
Anything else in an answer is refused. So is an answer past `MAX_ANSWER_BYTES`, a tensor that is
not a small contiguous vector (a stride-0 view of one value can claim a billion of them, and
turning it into numbers would allocate them all), and more than `MAX_ACTIONS` actions; all of it
is checked from the pickle's own arguments, before any tensor exists.

Faults: a server that cannot be reached at start is `RemotePolicyUnavailable` (one line, exit 2);
one lost mid-run makes calls fail fast while it reconnects with exponential backoff (the loop
holds the arm and counts late chunks meanwhile), then the session resumes with a fresh handshake.
An answer older than `staleness_ms`, or one that answers another observation, is dropped.
"""

from __future__ import annotations

import io
import json
import math
import pickle  # nosec: lerobot's wire format; answers are unpickled through an allowlist
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from .chunk import PolicyChunk, PolicyTiming
from .observation import Observation

# lerobot's SO-101 joints, in the order of its observation state and action features.
SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


ARM_JOINTS = 5  # the joints the shield drives, first in the state


@dataclass(frozen=True)
class ObservationLayout:
    """What a policy is sent: the arm's five joint positions (degrees, lerobot's SO-101 keys), then
    the gripper and the goal's five joint positions where the checkpoint takes them, and the
    external camera where it takes images. lerobot's server turns the named floats into
    `observation.state` in this order, so a checkpoint's state width says which layout it has."""

    gripper: bool = True
    goal: bool = False
    camera: bool = True

    @property
    def state_dim(self) -> int:
        return ARM_JOINTS + int(self.gripper) + ARM_JOINTS * int(self.goal)

    def state_names(self) -> list[str]:
        names = [f"{j}.pos" for j in SO101_JOINTS[:ARM_JOINTS]]
        names += ["gripper.pos"] if self.gripper else []
        return names + (goal_names(names[:ARM_JOINTS]) if self.goal else [])

    @classmethod
    def of_checkpoint(cls, checkpoint: str | Path) -> tuple[ObservationLayout, str | None]:
        """The layout a saved lerobot checkpoint was trained on (its `config.json`), and its one
        camera's key (None: it takes no image). ValueError names the file, the key and the value."""
        path = Path(checkpoint) / "config.json"
        try:
            features = json.loads(path.read_text())["input_features"]
            width = int(features["observation.state"]["shape"][0])
            goal = features.get(GOAL_FEATURE)
            goal_width = None if goal is None else int(goal["shape"][0])
        except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"{path}: input_features.observation.state.shape unreadable ({exc!r})") from None
        if width not in (ARM_JOINTS, ARM_JOINTS + 1):
            raise ValueError(
                f"{path}: input_features.observation.state.shape is [{width}]; this arm sends "
                f"{ARM_JOINTS} joints, or {ARM_JOINTS + 1} with the gripper"
            )
        if goal_width not in (None, ARM_JOINTS):
            raise ValueError(
                f"{path}: input_features.{GOAL_FEATURE}.shape is [{goal_width}]; a goal here is "
                f"the {ARM_JOINTS} arm joints"
            )
        if goal is not None and not _has_goal_step(Path(checkpoint)):
            raise ValueError(
                f"{path}: input_features has {GOAL_FEATURE}, which lerobot's PolicyServer does not pass "
                f"on; its preprocessor needs the step {GOAL_STEP} first (scripts/train_sim_policy.py "
                "puts it there)"
            )
        images = sorted(k for k in features if k.startswith("observation.images."))
        if len(images) > 1:
            raise ValueError(
                f"{path}: input_features has {len(images)} cameras ({images}); the rig sends one"
            )
        key = images[0].removeprefix("observation.images.") if images else None
        return cls(width == ARM_JOINTS + 1, goal is not None, camera=key is not None), key


GOAL_FEATURE = "observation.environment_state"
# What a goal-conditioned checkpoint takes as its environment state (the client always sends the
# goal's joints; the checkpoint's goal step makes the error from them): the goal's joints, or the
# goal minus the arm's joints, which a policy resolves finely near the goal, where the two
# absolute vectors differ by less than their spread over the data.
GOAL_INPUTS = ("joints", "error")


def check_goal_input(goal: str, where: str) -> None:
    """Refuse a goal input other than GOAL_INPUTS, naming where it was given."""
    if goal not in GOAL_INPUTS:
        raise ValueError(f"{where}: goal {goal!r} is not one of {GOAL_INPUTS}")


def goal_names(joint_names: list[str] | tuple[str, ...], goal: str = "joints") -> list[str]:
    """The goal's feature names, as the client sends them in the state and a dataset records them
    (`goal_shoulder_pan.pos`, ...; the goal's error: `goal_error_shoulder_pan.pos`, ...)."""
    prefix = "goal_" if goal == "joints" else "goal_error_"
    return [f"{prefix}{name}" for name in joint_names]


GOAL_STEP = "edge_runtime.policy.lerobot_goal.GoalFromState"  # the step lerobot loads by this path


def _has_goal_step(checkpoint: Path) -> bool:
    try:
        steps = json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]
    except (OSError, ValueError, KeyError):
        return False
    return bool(steps) and steps[0].get("class") == GOAL_STEP


class RemotePolicyUnavailable(RuntimeError):
    """The policy server cannot be used now; str(exc) says which server and why."""


class StaleChunk(RuntimeError):
    """An answer that came too late, or that answers an observation other than the one sent."""


@dataclass(frozen=True)
class RemotePolicyOptions:
    server: str = "127.0.0.1:8080"
    policy_type: str = "act"
    pretrained: str = ""
    actions_per_chunk: int = 50
    server_device: str = "cpu"
    timeout_ms: int = 2000
    staleness_ms: int = 1000
    load_timeout_s: float = 300.0
    camera_key: str = "front"
    tls_ca: str | None = None
    backoff_s: tuple[float, float] = (0.25, 8.0)
    layout: ObservationLayout = field(default_factory=ObservationLayout)


MAX_ANSWER_BYTES = 4 << 20  # a chunk of 50 six-joint actions pickles to a few tens of KB
MAX_ACTIONS = 1000
MAX_ACTION_VALUES = 64  # per action: lerobot's SO-101 has 6 joints


def _safe_load_storage(data: bytes):
    import torch

    return torch.load(io.BytesIO(data), weights_only=True)


def _checked_rebuild_tensor(storage, storage_offset, size, stride, *rest):
    """torch's `_rebuild_tensor_v2`, for a contiguous vector of at most MAX_ACTION_VALUES only."""
    import torch._utils

    size, stride = tuple(size), tuple(stride)
    if len(size) != 1 or not all(isinstance(v, int) for v in (storage_offset, *size, *stride)):
        raise pickle.UnpicklingError(f"the policy server's answer holds a tensor of shape {size}: refused")
    if not 0 < size[0] <= MAX_ACTION_VALUES:
        raise pickle.UnpicklingError(
            f"the policy server's answer holds an action of {size[0]} values "
            f"(at most {MAX_ACTION_VALUES}): refused"
        )
    if stride != (1,):
        raise pickle.UnpicklingError(
            f"the policy server's answer holds a tensor with stride {stride} (a view that repeats "
            "values, or skips them): refused"
        )
    if storage_offset < 0 or storage_offset + size[0] > len(storage):
        raise pickle.UnpicklingError("the policy server's answer holds a tensor past its storage: refused")
    return torch._utils._rebuild_tensor_v2(storage, storage_offset, size, stride, *rest)


class _AnswerUnpickler(pickle.Unpickler):
    """Only what a list of lerobot `TimedAction`s of torch tensors needs."""

    def find_class(self, module: str, name: str):
        if (module, name) == ("lerobot.async_inference.helpers", "TimedAction"):
            from lerobot.async_inference.helpers import TimedAction

            return TimedAction
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _checked_rebuild_tensor
        if (module, name) == ("torch.storage", "_load_from_bytes"):
            return _safe_load_storage
        if (module, name) == ("collections", "OrderedDict"):
            from collections import OrderedDict

            return OrderedDict
        raise pickle.UnpicklingError(f"the policy server's answer refers to {module}.{name}: refused")


def load_answer(data: bytes) -> list:
    """A `GetActions` payload, unpickled through the allowlist (and the size checks above)."""
    if len(data) > MAX_ANSWER_BYTES:
        raise pickle.UnpicklingError(
            f"the policy server's answer is {len(data)} bytes (at most {MAX_ANSWER_BYTES}): refused"
        )
    answer = _AnswerUnpickler(io.BytesIO(data)).load()
    if not isinstance(answer, list) or len(answer) > MAX_ACTIONS:
        n = len(answer) if isinstance(answer, list) else type(answer).__name__
        raise pickle.UnpicklingError(
            f"the policy server's answer is {n}, not a list of at most {MAX_ACTIONS}"
        )
    return answer


class LerobotAsyncClient:
    """One connection to a `PolicyServer`: handshake, one chunk per call, reconnect with backoff."""

    def __init__(
        self,
        options: RemotePolicyOptions,
        image_shape: tuple[int, int, int],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        import grpc
        from lerobot.async_inference.helpers import RemotePolicyConfig, map_robot_keys_to_lerobot_features
        from lerobot.transport import services_pb2, services_pb2_grpc

        self._grpc, self._pb2, self._pb2_grpc = grpc, services_pb2, services_pb2_grpc
        self.options, self.clock = options, clock
        # lerobot's features of an SO-101 follower (with the layout's extras), from its own mapping
        hardware: dict[str, Any] = {name: float for name in options.layout.state_names()}
        if options.layout.camera:
            hardware[options.camera_key] = tuple(image_shape)
        self.features = map_robot_keys_to_lerobot_features(SimpleNamespace(observation_features=hardware))
        self.policy_config = RemotePolicyConfig(
            options.policy_type,
            options.pretrained,
            self.features,
            options.actions_per_chunk,
            options.server_device,
        )
        self._channel: Any = None  # grpc channel and its stub, while connected
        self._stub: Any = None
        self._lock = threading.Lock()
        self._retry_at = -math.inf
        self._backoff = options.backoff_s[0]
        self._timestep = 0
        self.connected = False
        self.reconnects = 0

    # -- connection ----------------------------------------------------------------------

    def _open_channel(self):
        grpc, opts = self._grpc, self.options
        # gRPC itself refuses a larger message before it is read into memory
        limits = [("grpc.max_receive_message_length", MAX_ANSWER_BYTES)]
        if opts.tls_ca:
            with open(opts.tls_ca, "rb") as f:
                creds = grpc.ssl_channel_credentials(root_certificates=f.read())
            return grpc.secure_channel(opts.server, creds, options=limits)
        return grpc.insecure_channel(opts.server, options=limits)

    def connect(self, timeout_s: float) -> None:
        """Handshake: the server resets, then loads the policy. Raises RemotePolicyUnavailable."""
        grpc, pb2, opts = self._grpc, self._pb2, self.options
        self.close()
        channel = self._open_channel()
        try:
            grpc.channel_ready_future(channel).result(timeout=timeout_s)
            stub = self._pb2_grpc.AsyncInferenceStub(channel)
            stub.Ready(pb2.Empty(), timeout=timeout_s)
            setup = pb2.PolicySetup(data=pickle.dumps(self.policy_config))
            stub.SendPolicyInstructions(setup, timeout=opts.load_timeout_s)
        except grpc.FutureTimeoutError:
            channel.close()
            raise RemotePolicyUnavailable(
                f"policy server {opts.server}: no answer within {timeout_s:.1f} s (is it running? "
                "python -m lerobot.async_inference.policy_server --host=127.0.0.1 --port=8080)"
            ) from None
        except grpc.RpcError as exc:
            channel.close()
            raise RemotePolicyUnavailable(
                f"policy server {opts.server}: {exc.code().name}: {exc.details()}"
            ) from None
        self._channel, self._stub, self.connected = channel, stub, True

    def close(self) -> None:
        if self._channel is not None:
            self._channel.close()
        self._channel, self._stub, self.connected = None, None, False

    def _ensure_connected(self) -> None:
        now = self.clock()
        if self.connected:
            return
        if now < self._retry_at:
            raise RemotePolicyUnavailable(
                f"policy server {self.options.server} lost; reconnecting in {self._retry_at - now:.1f} s"
            )
        try:
            self.connect(timeout_s=min(2.0, self.options.timeout_ms / 1e3))
        except RemotePolicyUnavailable:
            self._retry_at = self.clock() + self._backoff
            self._backoff = min(2 * self._backoff, self.options.backoff_s[1])
            raise
        self.reconnects += 1
        self._backoff = self.options.backoff_s[0]

    # -- one chunk -------------------------------------------------------------------------

    def infer(self, observation: dict) -> tuple[np.ndarray, float, float]:
        """(actions (k, d) in lerobot's units, send ms, wait ms) for one raw observation."""
        from lerobot.async_inference.helpers import TimedObservation
        from lerobot.transport.utils import send_bytes_in_chunks

        grpc, pb2, opts = self._grpc, self._pb2, self.options
        with self._lock:
            self._ensure_connected()
            self._timestep += 1
            sent = self._timestep
            obs = TimedObservation(time.time(), sent, observation=observation, must_go=True)
            t0 = self.clock()
            try:
                chunks = send_bytes_in_chunks(pickle.dumps(obs), pb2.Observation, silent=True)
                self._stub.SendObservations(chunks, timeout=opts.timeout_ms / 1e3)
                t1 = self.clock()
                answer = self._stub.GetActions(pb2.Empty(), timeout=opts.timeout_ms / 1e3)
            except grpc.RpcError as exc:
                self.close()
                self._retry_at = self.clock() + self._backoff
                raise RemotePolicyUnavailable(
                    f"policy server {opts.server}: {exc.code().name}; holding while it reconnects"
                ) from None
            t2 = self.clock()
        if not answer.data:
            raise StaleChunk(f"policy server {opts.server} had no chunk for observation {sent}")
        timed = load_answer(answer.data)
        if not timed or timed[0].get_timestep() != sent:
            got = timed[0].get_timestep() if timed else None
            raise StaleChunk(f"the chunk answers observation {got}, not {sent}: dropped")
        if (t2 - t0) * 1e3 > opts.staleness_ms:
            age = 1e3 * (t2 - t0)
            raise StaleChunk(f"chunk {age:.0f} ms old > staleness_ms {opts.staleness_ms}: dropped")
        vectors = [a.get_action() for a in timed]
        if len({tuple(v.shape) for v in vectors}) != 1:
            raise ValueError(
                f"the server's actions differ in shape: {sorted({tuple(v.shape) for v in vectors})}"
            )
        actions = np.stack([np.asarray(v.numpy(), dtype=float) for v in vectors])
        return actions, (t1 - t0) * 1e3, (t2 - t1) * 1e3


class LerobotAsyncPolicy:
    """The loop's policy: arm joints (rad) in, arm joint targets (rad) for this step onward out.
    `goal`: the task's goal joints (rad), for a goal-conditioned checkpoint (a simulated
    episode's; the real rig has none, and such a checkpoint is refused there)."""

    def __init__(
        self,
        client: LerobotAsyncClient,
        task: str,
        gripper: float = 0.0,
        goal: np.ndarray | None = None,
    ) -> None:
        self.client, self.task, self.n, self.gripper = client, task, ARM_JOINTS, gripper
        layout = client.options.layout
        if layout.goal and goal is None:
            raise ValueError(
                f"the policy {client.options.pretrained or client.options.server} takes the task's goal "
                "joints in its state; this rig gives none (only a simulated episode has one)"
            )
        self.goal_deg = None if not layout.goal or goal is None else np.degrees(np.asarray(goal, float))

    def observation(self, observation: Observation) -> dict:
        """lerobot's raw observation: `<joint>.pos` in degrees (the layout's extras after them),
        the camera frame where the policy takes it, the task."""
        layout = self.client.options.layout
        values = list(np.degrees(np.asarray(observation.q, dtype=float)))
        values += [float(self.gripper)] if layout.gripper else []
        values += list(self.goal_deg) if self.goal_deg is not None else []
        obs: dict[str, Any] = {name: float(v) for name, v in zip(layout.state_names(), values, strict=True)}
        if layout.camera:
            obs[self.client.options.camera_key] = observation.feed().latest()
        obs["task"] = self.task
        return obs

    def __call__(self, observation: Observation) -> PolicyChunk:
        t0 = time.perf_counter()
        actions, send_ms, wait_ms = self.client.infer(self.observation(observation))
        if actions.ndim != 2 or actions.shape[1] < self.n:
            raise ValueError(f"the server's actions have shape {actions.shape}; need (k, >= {self.n})")
        targets = np.radians(actions[:, : self.n])
        timing = PolicyTiming((time.perf_counter() - t0) * 1e3, send_ms=send_ms, server_ms=wait_ms)
        return PolicyChunk(targets, timing)
