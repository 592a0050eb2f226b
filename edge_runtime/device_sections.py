"""The device map's sections as typed schemas (pydantic): the arm, the camera, the server, and each
workload's options. Strict and closed: an unknown key or a string where a number goes is refused,
and every number has its bounds here, once."""

from __future__ import annotations

import math
import os
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

_DEVICE = r"^(CPU|GPU(\.\d+)?|NPU|AUTO|cpu|gpu(\.\d+)?|npu|auto)$"
TEXT_HELP = "must not hold control characters (a NUL, an escape, a carriage return)"
# Free text and paths: no control characters but tab and newline (a NUL would reach the OS as a
# path or an address and fail far from here).
Text = Annotated[str, Field(min_length=1, max_length=4096, pattern=r"^[^\x00-\x08\x0b-\x1f\x7f]*$")]
Host = Annotated[str, Field(min_length=1, max_length=253, pattern=r"^[A-Za-z0-9._:\[\]%-]+$")]


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class ControlSection(Section):
    rate_hz: Annotated[float, Field(ge=1, le=1000, allow_inf_nan=False)] = 20.0


class ArmSection(Section):
    backend: Literal["sim", "so101"] = "sim"
    port: Text | None = None
    calibration_dir: Text | None = None
    id: Text | None = None
    max_step_deg: Annotated[float, Field(gt=0, le=30, allow_inf_nan=False)] | None = None
    hold_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] | None = None
    io_timeout_ms: Annotated[int, Field(ge=1, le=10_000)] | None = None
    setup_timeout_ms: Annotated[int, Field(ge=1, le=10_000)] | None = None


class CameraSection(Section):
    backend: Literal["sim", "d455"] = "sim"
    serial: Text | None = None
    extrinsics: Text | None = None
    width: Annotated[int, Field(ge=16, le=4096)] | None = None
    height: Annotated[int, Field(ge=16, le=4096)] | None = None
    fps: Annotated[int, Field(ge=1, le=300)] | None = None
    timeout_ms: Annotated[int, Field(ge=1, le=10_000)] | None = None
    hold_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] | None = None
    wrist: Text | Annotated[int, Field(ge=0, le=255)] | None = None


class ServerSection(Section):
    host: Host = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    token_env: Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,127}$")] | None = None
    max_streams: Annotated[int, Field(ge=1, le=1000)] = 8
    max_connections: Annotated[int, Field(ge=16, le=10_000, strict=True)] = 256
    head_timeout_s: Annotated[float, Field(gt=0, le=300, allow_inf_nan=False)] = 10.0
    docs: bool = False


class InferenceOptions(Section):
    """How OpenVINO runs one model: its inference threads (CPU), streams and precision. Unset
    keys keep OpenVINO's defaults, except the policy's threads on the CPU (`policy_threads`)."""

    threads: Annotated[int, Field(ge=1, le=1024)] | None = None
    streams: Annotated[int, Field(ge=1, le=64)] | None = None
    precision: Literal["f32", "bf16", "f16"] | None = None

    def openvino_properties(self, device: str, default_threads: int | None = None) -> dict[str, object]:
        """compile_model's configuration for `device` (threads apply to the CPU plugin only)."""
        props: dict[str, object] = {"PERFORMANCE_HINT": "LATENCY"}
        threads = self.threads if self.threads is not None else default_threads
        if threads is not None and device.upper().startswith("CPU"):
            props["INFERENCE_NUM_THREADS"] = int(threads)
        if self.streams is not None:
            props["NUM_STREAMS"] = int(self.streams)
        if self.precision is not None:
            props["INFERENCE_PRECISION_HINT"] = self.precision
        return props


def policy_threads(cores: int | None = None) -> int:
    """The policy's default CPU threads: every core but one, which the control loop and the flow
    tracker keep (a policy call on all cores preempts the 20 Hz step)."""
    cores = cores if cores is not None else (os.cpu_count() or 1)
    return max(1, cores - 1)


class PolicyOptions(InferenceOptions):
    kind: Literal["scripted", "pi05", "lerobot-async", "lerobot"] = "scripted"
    chunk: Annotated[int, Field(ge=1, le=1000)] = 10
    export: Text | None = None
    task: Text | None = None
    steps: Annotated[int, Field(ge=1, le=100)] = 5
    cache_dir: Text | None = None
    config: Text | None = None  # which export configuration a profile compares (informational)
    # kind: lerobot-async (a lerobot PolicyServer on another machine; edge_runtime/policy/lerobot_async.py)
    server: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-\[\]:]{1,255}:[0-9]{1,5}$")] = "127.0.0.1:8080"
    policy_type: Annotated[str, Field(pattern=r"^[a-z0-9_]{1,32}$")] = "pi05"
    pretrained: Text | None = None
    actions_per_chunk: Annotated[int, Field(ge=1, le=1000)] = 50
    chunk_size_threshold: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.5
    timeout_ms: Annotated[int, Field(ge=1, le=600_000)] = 2000
    staleness_ms: Annotated[int, Field(ge=1, le=600_000)] = 1000
    server_device: Annotated[str, Field(pattern=r"^[a-z]{2,8}(:[0-9]{1,2})?$")] = "cpu"
    camera_key: Annotated[str, Field(pattern=r"^[A-Za-z0-9_]{1,64}$")] = "front"
    tls_ca: Text | None = None
    # kind: lerobot (a local checkpoint served by a PolicyServer this run starts; policy/local_server.py)
    python: Text | None = None  # the interpreter with lerobot's async inference (default: this one)
    server_restarts: Annotated[int, Field(ge=0, le=100)] = 3

    def prefetch(self) -> int:
        """Actions left in a chunk when the next is asked for: lerobot's `chunk_size_threshold`
        for a remote policy (at least the local policies' 4)."""
        if self.kind not in ("lerobot-async", "lerobot"):
            return 4
        return max(4, math.ceil(self.chunk_size_threshold * self.actions_per_chunk))

    def remote_options(self):
        from .policy.lerobot_async import RemotePolicyOptions

        return RemotePolicyOptions(
            server=self.server,
            policy_type=self.policy_type,
            pretrained=self.pretrained or "",
            actions_per_chunk=self.actions_per_chunk,
            server_device=self.server_device,
            timeout_ms=self.timeout_ms,
            staleness_ms=self.staleness_ms,
            camera_key=self.camera_key,
            tls_ca=self.tls_ca,
        )


class DetectorOptions(InferenceOptions):
    """`max_hazards`: how many boxes above the score threshold are kept at reset, each fitted and
    tracked as a hazard of its own (the shield takes a row per guard and hazard).

    `offline_latency_ms`: off the clock (`evaluate`, `run --no-realtime`) a re-detection runs
    inline and takes no time; its fit is then taken up this much frame time after the frame it
    was made on, as if the detector had taken that long (by default the paper's Grounding DINO
    on the iGPU, 457.8 ms at p50 for two views, so that the benchmark is not flattered by the
    simulator's instant segmentation). In real time it takes what it takes."""

    model_dir: Text | None = None
    max_hazards: Annotated[int, Field(ge=1, le=8, strict=True)] = 1
    offline_latency_ms: Annotated[float, Field(ge=0, le=60_000, allow_inf_nan=False)] = 460.0


class FlowOptions(Section):
    """OpenCV's worker threads in the loop process (null: OpenCV's default, one per core). One
    keeps sparse LK, a few dozen points, off the cores that the renderer and the policy need.

    The cadence's stride is the longest, for a still hazard; a moving one is measured often enough
    that it travels at most `travel_mm` between measurements, never more often than every
    `min_stride` steps (a stale estimate is measured at `min_stride`)."""

    threads: Annotated[int, Field(ge=1, le=256)] | None = 1
    min_stride: Annotated[int, Field(ge=1, le=10_000, strict=True)] = 1
    travel_mm: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)] = 12.5

    def apply(self) -> int:
        """Set OpenCV's thread count for this process; returns what OpenCV then reports."""
        import cv2

        cv2.setNumThreads(-1 if self.threads is None else self.threads)
        return int(cv2.getNumThreads())


class NamerOptions(Section):
    model_dir: Text | None = None
    phrase: Text = "hazard"
    candidates: Annotated[list[Text], Field(max_length=100)] | None = None
    instruction: Text | None = None


class NoOptions(Section):
    pass


class WorkloadSection(Section):
    device: Annotated[str, Field(pattern=_DEVICE)]
    cadence: Annotated[str, Field(max_length=64)]
    fallback: Annotated[list[Annotated[str, Field(pattern=_DEVICE)]], Field(max_length=8)] = []
    options: dict = {}
