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
from typing import NoReturn, TypeVar

from pydantic import ValidationError

from bounded_yaml import YamlInputError, clip, read_yaml, short
from hardware.descriptions import SO101_GUARDS_FILE

from .configuration import dataclass_from_dict
from .device_sections import (
    TEXT_HELP,
    ArmSection,
    CameraSection,
    ControlSection,
    DetectorOptions,
    FlowOptions,
    NamerOptions,
    NoOptions,
    PolicyOptions,
    Section,
    ServerSection,
    WorkloadSection,
)
from .loop.hazard_estimate import UncertaintyConfig
from .loop.planner import PlannerConfig
from .loop.recovery_config import RecoveryConfig
from .robots import load_guards
from .shield import ShieldConfig
from .shield.chunk_pass import ChunkPassConfig

WORKLOADS = ("policy", "detector", "namer", "barrier", "flow")
REQUIRED_WORKLOADS = ("policy", "barrier")
ARM_BACKENDS = ("sim", "so101")
CAMERA_BACKENDS = ("sim", "d455")
ENERGY_SOURCES = ("rapl-psys", "none")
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


class DeviceMapError(ValueError):
    """A device map is malformed; the message names file, key and value."""


S = TypeVar("S", bound=Section)
C = TypeVar("C")


OPTIONS: dict[str, type[Section]] = {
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
    options: Section = field(default_factory=lambda: NoOptions())  # the workload's options model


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
    arm, camera = _rig_sections(path, doc)
    energy = doc.get("energy", "rapl-psys")
    if energy not in ENERGY_SOURCES:
        _fail(path, "energy", energy, f"must be one of {ENERGY_SOURCES}")

    raw = doc.get("workloads")
    if not isinstance(raw, dict) or any(w not in raw for w in REQUIRED_WORKLOADS):
        _fail(
            path, "workloads", raw, f"a mapping with at least {' and '.join(REQUIRED_WORKLOADS)} is required"
        )
    workloads = {name: _workload(path, name, spec, check_models) for name, spec in raw.items()}

    shield = _shield_section(path, doc, rate, arm)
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


def _rig_sections(path: Path, doc: dict) -> tuple[ArmSection, CameraSection]:
    """The arm and camera sections, their paths resolved against the map's folder."""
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

    return arm, camera


def _shield_section(path: Path, doc: dict, rate: float, arm: ArmSection) -> ShieldConfig:
    """The shield's section over its defaults: its step from the control rate, its command box
    within the real arm's step bound, its guards named in the arm's guard file."""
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
    return shield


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
