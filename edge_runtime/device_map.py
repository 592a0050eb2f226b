"""Device maps: which device runs each workload, at which cadence, on which arm and camera.

One typed schema (pydantic), validated once at load: every number has bounds, every section and
workload its own fields, and the first error is one line naming the file, the key and the value
(cut to 80 characters). The file itself is read within bounds (`bounded_yaml`). Paths are
resolved against the project root, and model directories must exist. Devices are then resolved
against what OpenVINO reports on this machine, applying each workload's fallbacks.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, NoReturn, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bounded_yaml import YamlInputError, clip, read_yaml, short
from hardware.descriptions import SO101_GUARDS_FILE

from .configuration import dataclass_from_dict
from .loop.hazard_estimate import UncertaintyConfig
from .loop.planner import PlannerConfig
from .loop.recovery import RecoveryConfig
from .robots import load_guards
from .shield import ShieldConfig
from .shield.chunk_pass import ChunkPassConfig

WORKLOADS = ("policy", "detector", "namer", "barrier", "flow")
REQUIRED_WORKLOADS = ("policy", "barrier")
ARM_BACKENDS = ("sim", "so101")
CAMERA_BACKENDS = ("sim", "d455")
ENERGY_SOURCES = ("rapl-psys", "none")
_DEVICE = r"^(CPU|GPU(\.\d+)?|NPU|AUTO|cpu|gpu(\.\d+)?|npu|auto)$"
_STRIDE = re.compile(r"^stride\s+([0-9]+)$", re.ASCII)  # ASCII digits only: "stride ٥" is no 5
MAX_STRIDE = 100  # at 20 Hz, one update every 5 s: anything rarer means the hazard is never tracked
TOP_KEYS = {
    "control",
    "arm",
    "camera",
    "energy",
    "workloads",
    "shield",
    "server",
    "recovery",
    "uncertainty",
    "chunk_pass",
    "planner",
}
DEVICE_MAPS_DIR = Path(__file__).resolve().parents[1] / "device_maps"

PATTERN_HELP = {
    "device": "device must be CPU, GPU, GPU.<n>, NPU or AUTO",
    "fallback": "device must be CPU, GPU, GPU.<n>, NPU or AUTO",
    "token_env": "must be the name of an environment variable",
    "host": "must be a host name or an IP address",
}
TEXT_HELP = "must not hold control characters (a NUL, an escape, a carriage return)"
# Free text and paths: no control characters but tab and newline (a NUL would reach the OS as a
# path or an address and fail far from here).
Text = Annotated[str, Field(min_length=1, max_length=4096, pattern=r"^[^\x00-\x08\x0b-\x1f\x7f]*$")]
Host = Annotated[str, Field(min_length=1, max_length=253, pattern=r"^[A-Za-z0-9._:\[\]%-]+$")]


class DeviceMapError(ValueError):
    """A device map is malformed; the message names file, key and value."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


S = TypeVar("S", bound=_Section)
C = TypeVar("C")


class ControlSection(_Section):
    rate_hz: Annotated[float, Field(ge=1, le=1000, allow_inf_nan=False)] = 20.0


class ArmSection(_Section):
    backend: Literal["sim", "so101"] = "sim"
    port: Text | None = None
    calibration_dir: Text | None = None
    id: Text | None = None
    max_step_deg: Annotated[float, Field(gt=0, le=30, allow_inf_nan=False)] | None = None
    hold_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] | None = None
    io_timeout_ms: Annotated[int, Field(ge=1, le=10_000)] | None = None
    setup_timeout_ms: Annotated[int, Field(ge=1, le=10_000)] | None = None


class CameraSection(_Section):
    backend: Literal["sim", "d455"] = "sim"
    serial: Text | None = None
    extrinsics: Text | None = None
    width: Annotated[int, Field(ge=16, le=4096)] | None = None
    height: Annotated[int, Field(ge=16, le=4096)] | None = None
    fps: Annotated[int, Field(ge=1, le=300)] | None = None
    timeout_ms: Annotated[int, Field(ge=1, le=10_000)] | None = None
    hold_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] | None = None
    wrist: Text | Annotated[int, Field(ge=0, le=255)] | None = None


class ServerSection(_Section):
    host: Host = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    token_env: Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,127}$")] | None = None
    max_streams: Annotated[int, Field(ge=1, le=1000)] = 8
    max_connections: Annotated[int, Field(ge=16, le=10_000, strict=True)] = 256
    head_timeout_s: Annotated[float, Field(gt=0, le=300, allow_inf_nan=False)] = 10.0
    docs: bool = False


class InferenceOptions(_Section):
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


class FlowOptions(_Section):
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


class NamerOptions(_Section):
    model_dir: Text | None = None
    phrase: Text = "hazard"
    candidates: Annotated[list[Text], Field(max_length=100)] | None = None
    instruction: Text | None = None


class NoOptions(_Section):
    pass


OPTIONS: dict[str, type[_Section]] = {
    "policy": PolicyOptions,
    "detector": DetectorOptions,
    "namer": NamerOptions,
    "barrier": NoOptions,
    "flow": FlowOptions,
}
# What each workload's cadence can be: the runtime runs the barrier every step, the policy per
# chunk, the detector and namer at reset, and the flow tracker every step or every N steps.
CADENCES = {
    "barrier": ("step",),
    "policy": ("chunk",),
    "detector": ("reset",),
    "namer": ("reset",),
    "flow": ("step", "stride"),
}
PATH_OPTIONS = {"model_dir": "model directory", "export": "export directory", "cache_dir": None}
# What a directory must hold to be the export it is named as (an export written by
# `edge-runtime export`, or an OpenVINO IR for the namer's VLM); "*.xml": any IR file.
EXPORT_FILES = {
    ("detector", "model_dir"): ("manifest.json", "detector.xml"),
    ("namer", "model_dir"): ("*.xml",),
    ("policy", "export"): ("manifest.json",),
}


def _missing_export_files(workload: str, option: str, directory: Path) -> list[str]:
    missing = []
    for name in EXPORT_FILES.get((workload, option), ()):
        found = next(directory.glob(name), None) is not None if "*" in name else (directory / name).is_file()
        if not found:
            missing.append(name)
    return missing


class WorkloadSection(_Section):
    device: Annotated[str, Field(pattern=_DEVICE)]
    cadence: Annotated[str, Field(max_length=64)]
    fallback: Annotated[list[Annotated[str, Field(pattern=_DEVICE)]], Field(max_length=8)] = []
    options: dict = {}


@dataclass(frozen=True)
class Cadence:
    kind: str  # "step", "stride", "chunk", "reset"
    stride: int = 1

    def __str__(self) -> str:
        return f"stride {self.stride}" if self.kind == "stride" else self.kind


@dataclass(frozen=True)
class WorkloadSpec:
    name: str
    device: str
    cadence: Cadence
    fallback: tuple[str, ...] = ()
    options: _Section = field(default_factory=lambda: NoOptions())  # the workload's options model


def flow_stride(workloads: dict) -> int:
    """The flow cadence's stride in control steps (1 where the flow runs every step or not at all):
    the longest between measurements, a still hazard's."""
    flow = workloads.get("flow")
    return flow.cadence.stride if flow is not None and flow.cadence.kind == "stride" else 1


@dataclass(frozen=True)
class DeviceMap:
    path: Path
    rate_hz: float
    arm: ArmSection
    camera: CameraSection
    energy: str
    workloads: dict[str, WorkloadSpec]
    shield: ShieldConfig
    server: ServerSection
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    uncertainty: UncertaintyConfig = field(default_factory=lambda: UncertaintyConfig(enabled=False))
    chunk_pass: ChunkPassConfig = field(default_factory=ChunkPassConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    def _options(self, name: str, kind: type[S]) -> S:
        """A workload's options (its model's defaults where the map does not run it)."""
        w = self.workloads.get(name)
        opts = w.options if w is not None else kind()
        if not isinstance(opts, kind):
            raise DeviceMapError(f"{self.path}: workloads.{name}.options: not {kind.__name__}")
        return opts

    @property
    def policy_options(self) -> PolicyOptions:
        return self._options("policy", PolicyOptions)

    @property
    def detector_options(self) -> DetectorOptions:
        return self._options("detector", DetectorOptions)

    @property
    def namer_options(self) -> NamerOptions:
        return self._options("namer", NamerOptions)

    @property
    def flow_options(self) -> FlowOptions:
        return self._options("flow", FlowOptions)

    @property
    def flow_stride(self) -> int:
        return flow_stride(self.workloads)

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


def _fail(path: Path, key: str, value, why: str) -> NoReturn:
    raise DeviceMapError(f"{path}: {key}: {short(value)}: {why}")


def _section(path: Path, model: type[S], key: str, raw) -> S:
    """`model` from `raw`; the first validation error as one DeviceMapError line."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        _fail(path, key, raw, "expected a mapping")
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(p) for p in (key, *err["loc"]) if not str(p).startswith("function-"))
        if err["type"] == "extra_forbidden":
            known = sorted(model.model_fields)
            _fail(path, loc, err["input"], f"unknown key; known: {known}")
        if err["type"] == "string_pattern_mismatch":
            field_name = next(str(p) for p in err["loc"] if isinstance(p, str))
            _fail(path, loc, err["input"], PATTERN_HELP.get(field_name, TEXT_HELP))
        _fail(path, loc, err["input"], err["msg"])


def _resolve(path: Path, value: str) -> str:
    """A path in a device map: absolute, or relative to the project root (the folder that holds
    device_maps/), so that a map means the same files from any working directory."""
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else path.resolve().parent.parent / p)


def _cadence(path: Path, key: str, value: str) -> Cadence:
    text = value.strip().lower()
    if text in ("step", "chunk", "reset"):
        return Cadence(text)
    m = _STRIDE.match(text)
    if m and 1 <= int(m.group(1)) <= MAX_STRIDE:
        return Cadence("stride", int(m.group(1)))
    _fail(path, key, value, f"cadence must be step, chunk, reset or 'stride N' (1 <= N <= {MAX_STRIDE})")
    raise AssertionError  # unreachable


def _workload(path: Path, name: str, raw, check_models: bool) -> WorkloadSpec:
    key = f"workloads.{name}"
    if name not in WORKLOADS:
        _fail(path, key, raw, f"unknown workload; known: {WORKLOADS}")
    spec = _section(path, WorkloadSection, key, raw)
    opts = _section(path, OPTIONS[name], f"{key}.options", spec.options)
    for opt, what in PATH_OPTIONS.items():
        value = getattr(opts, opt, None)
        if value is not None:
            opts = opts.model_copy(update={opt: _resolve(path, value)})
            if check_models and what is not None:
                directory = Path(getattr(opts, opt))
                if not directory.is_dir():
                    _fail(path, f"{key}.options.{opt}", getattr(opts, opt), f"no such {what}")
                missing = _missing_export_files(name, opt, directory)
                if missing:
                    real = directory.resolve()
                    via = f" (a link to {real})" if real != directory else ""
                    _fail(
                        path,
                        f"{key}.options.{opt}",
                        getattr(opts, opt),
                        f"not a {name} export{via}: no {', '.join(missing)} in it",
                    )
    cadence = _cadence(path, f"{key}.cadence", spec.cadence)
    if cadence.kind not in CADENCES[name]:
        allowed = " or ".join("'stride N'" if c == "stride" else c for c in CADENCES[name])
        _fail(path, f"{key}.cadence", spec.cadence, f"the {name} runs at {allowed}")
    return WorkloadSpec(
        name,
        spec.device.upper(),
        cadence,
        tuple(d.upper() for d in spec.fallback),
        opts,
    )


def load_device_map(path: str | os.PathLike, check_models: bool = True) -> DeviceMap:
    """The validated map. `check_models=False` skips the model-directory checks, for commands
    that use only the arm and camera (calibration happens before any export)."""
    path = Path(path)
    if not path.is_file():
        raise DeviceMapError(f"{path}: device map file not found")
    try:
        doc = read_yaml(path)
    except YamlInputError as exc:
        raise DeviceMapError(str(exc)) from None
    if not isinstance(doc, dict):
        raise DeviceMapError(f"{path}: expected a mapping at the top level, got {short(doc)}")
    unknown = sorted(set(doc) - TOP_KEYS)
    if unknown:
        _fail(path, unknown[0], doc[unknown[0]], f"unknown key; known: {sorted(TOP_KEYS)}")

    rate = _section(path, ControlSection, "control", doc.get("control")).rate_hz
    arm = _section(path, ArmSection, "arm", doc.get("arm"))
    camera = _section(path, CameraSection, "camera", doc.get("camera"))
    if arm.calibration_dir is not None:
        calibration_dir = _resolve(path, arm.calibration_dir)
        arm = arm.model_copy(update={"calibration_dir": calibration_dir})
        if not Path(calibration_dir).is_dir():
            _fail(path, "arm.calibration_dir", calibration_dir, "directory not found")
    # camera.extrinsics is checked when the camera connects: a missing file there is one of the
    # things `run` lists as missing (it comes from calibration), not a malformed map.
    if camera.extrinsics is not None:
        camera = camera.model_copy(update={"extrinsics": _resolve(path, camera.extrinsics)})

    energy = doc.get("energy", "rapl-psys")
    if energy not in ENERGY_SOURCES:
        _fail(path, "energy", energy, f"must be one of {ENERGY_SOURCES}")

    raw = doc.get("workloads")
    if not isinstance(raw, dict) or any(w not in raw for w in REQUIRED_WORKLOADS):
        _fail(
            path, "workloads", raw, f"a mapping with at least {' and '.join(REQUIRED_WORKLOADS)} is required"
        )
    workloads = {name: _workload(path, name, spec, check_models) for name, spec in raw.items()}

    shield_raw = doc.get("shield", {})
    shield_raw = {} if shield_raw is None else shield_raw  # `shield:` with nothing under it
    if not isinstance(shield_raw, dict):  # false, 0 and [] are not "the defaults"
        _fail(path, "shield", shield_raw, "expected a mapping")
    if "dt" in shield_raw:
        _fail(
            path, "shield.dt", shield_raw["dt"], "the shield's step is 1 / control.rate_hz; set that instead"
        )
    shield_raw = {"dt": 1.0 / rate, **shield_raw}
    if arm.backend == "so101":
        # The command box is the arm's own step bound, so that what the shield certifies is what
        # the arm's step guard lets through (it never has to clip a certified command).
        box = math.radians(arm.max_step_deg or 4.0) * rate
        limit = shield_raw.get("command_limit")
        if limit is None:
            shield_raw["command_limit"] = box
        elif type(limit) in (int, float):
            shield_raw["command_limit"] = min(limit, box)
        # anything else ("fast", true, [1, 2]) is left for ShieldConfig to refuse, by name
    try:
        shield = ShieldConfig.from_dict(shield_raw, where=f"{path}: shield")
    except ValueError as exc:
        raise DeviceMapError(clip(str(exc), 400)) from None
    try:
        load_guards(SO101_GUARDS_FILE).select(shield.guards)
    except ValueError as exc:
        _fail(path, "shield.guards", list(shield.guards), clip(str(exc), 300))
    # A tracked hazard's predicted radius (the chunk pass's, the planner's) grows only until its
    # next measurement: by default the flow cadence's longest stride, a still hazard's.
    remeasure_s = flow_stride(workloads) / float(rate)
    server = _section(path, ServerSection, "server", doc.get("server"))
    return DeviceMap(
        path,
        float(rate),
        arm,
        camera,
        energy,
        workloads,
        shield,
        server,
        _loop_section(path, doc, "recovery", RecoveryConfig, remeasure_s),
        _loop_section(path, doc, "uncertainty", UncertaintyConfig, remeasure_s),
        _loop_section(path, doc, "chunk_pass", ChunkPassConfig, remeasure_s),
        _loop_section(path, doc, "planner", PlannerConfig, remeasure_s),
    )


def _loop_section(path: Path, doc: dict, key: str, kind: type[C], remeasure_s: float) -> C:
    """One of the loop's sections: present means enabled (its keys over the defaults), absent off."""
    raw = doc.get(key)
    if raw is not None and not isinstance(raw, dict):
        _fail(path, key, raw, "expected a mapping")
    data = {"enabled": True, **raw} if raw is not None else {"enabled": False}
    if key in ("chunk_pass", "planner"):
        data.setdefault("remeasure_s", remeasure_s)
    try:
        return dataclass_from_dict(kind, data, where=f"{path}: {key}")
    except ValueError as exc:
        raise DeviceMapError(clip(str(exc), 400)) from None


@dataclass(frozen=True)
class ResolvedDevice:
    workload: str
    requested: str
    device: str | None  # None: nothing in the requested + fallback list is available
    full_name: str
    note: str = ""


def available_devices() -> tuple[dict[str, str], str]:
    """{device: full name} from OpenVINO, or CPU alone (with the reason) when it is absent."""
    try:
        import openvino as ov
    except ImportError:
        return {"CPU": cpu_name()}, "OpenVINO is not installed; only CPU is known"
    core = ov.Core()
    out = {}
    for d in core.available_devices:
        try:
            out[d] = str(core.get_property(d, "FULL_DEVICE_NAME"))
        except Exception:  # a plugin that cannot describe itself is still usable
            out[d] = d
    return out, ""


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "CPU"


def resolve(dmap: DeviceMap, devices: dict[str, str]) -> dict[str, ResolvedDevice]:
    """Pick each workload's device: the requested one if present, else the first fallback."""
    out = {}
    for name, spec in dmap.workloads.items():
        chosen, note = None, ""
        for i, cand in enumerate((spec.device, *spec.fallback)):
            if cand == "AUTO" or cand in devices or (cand == "GPU" and "GPU.0" in devices):
                chosen = cand
                if i > 0:
                    note = f"{spec.device} unavailable, fell back to {cand}"
                break
        full = devices.get(chosen, chosen or "") if chosen else ""
        if chosen is None:
            note = f"none of {[spec.device, *spec.fallback]} available (have {sorted(devices)})"
        out[name] = ResolvedDevice(name, spec.device, chosen, full, note)
    return out
