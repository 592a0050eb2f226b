"""Device maps: which device runs each workload, at which cadence, on which arm and camera.

Validated once at load; every error names the file, the key and the value. Devices are then
resolved against what OpenVINO reports on this machine, applying each workload's fallbacks.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .hazard_sources import UncertaintyConfig
from .recovery import RecoveryConfig
from .shield import ShieldConfig

WORKLOADS = ("policy", "detector", "namer", "barrier", "flow")
ARM_BACKENDS = ("sim", "so101")
CAMERA_BACKENDS = ("sim", "d455")
ENERGY_SOURCES = ("rapl-psys", "none")
_DEVICE = re.compile(r"^(CPU|GPU(\.\d+)?|NPU|AUTO)$")
_STRIDE = re.compile(r"^stride\s+(\d+)$")
TOP_KEYS = {"control", "arm", "camera", "energy", "workloads", "shield", "server", "recovery", "uncertainty"}
DEVICE_MAPS_DIR = Path(__file__).resolve().parents[1] / "device_maps"


PATH_OPTIONS = {"model_dir", "export", "cache_dir"}  # workload options that name files


def _resolve(path: Path, value) -> str:
    """A path in a device map: absolute, or relative to the project root (the folder that holds
    device_maps/), so that a map means the same files from any working directory."""
    p = Path(str(value)).expanduser()
    return str(p if p.is_absolute() else path.resolve().parent.parent / p)


class DeviceMapError(ValueError):
    """A device map is malformed; the message names file, key and value."""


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
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class DeviceMap:
    path: Path
    rate_hz: float
    arm: dict
    camera: dict
    energy: str
    workloads: dict[str, WorkloadSpec]
    shield: ShieldConfig
    server: dict
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    uncertainty: UncertaintyConfig = field(default_factory=lambda: UncertaintyConfig(enabled=False))

    @property
    def flow_stride(self) -> int:
        flow = self.workloads.get("flow")
        return flow.cadence.stride if flow is not None and flow.cadence.kind == "stride" else 1

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


def _fail(path: Path, key: str, value, why: str):
    raise DeviceMapError(f"{path}: {key}: {value!r}: {why}")


def _mapping(path: Path, key: str, value, allowed: set[str]) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        _fail(path, key, value, "expected a mapping")
    unknown = sorted(set(value) - allowed)
    if unknown:
        _fail(path, f"{key}.{unknown[0]}", value[unknown[0]], f"unknown key; known: {sorted(allowed)}")
    return value


def _device(path: Path, key: str, value) -> str:
    if not isinstance(value, str) or not _DEVICE.match(value.upper()):
        _fail(path, key, value, "device must be CPU, GPU, GPU.<n>, NPU or AUTO")
    return value.upper()


def _cadence(path: Path, key: str, value) -> Cadence:
    text = str(value).strip().lower()
    if text in ("step", "chunk", "reset"):
        return Cadence(text)
    m = _STRIDE.match(text)
    if m and int(m.group(1)) >= 1:
        return Cadence("stride", int(m.group(1)))
    _fail(path, key, value, "cadence must be step, chunk, reset or 'stride N' (N >= 1)")
    raise AssertionError  # unreachable


def load_device_map(path: str | os.PathLike) -> DeviceMap:
    path = Path(path)
    if not path.is_file():
        raise DeviceMapError(f"{path}: device map file not found")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DeviceMapError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise DeviceMapError(f"{path}: expected a mapping at the top level")
    unknown = sorted(set(doc) - TOP_KEYS)
    if unknown:
        _fail(path, unknown[0], doc[unknown[0]], f"unknown key; known: {sorted(TOP_KEYS)}")

    control = _mapping(path, "control", doc.get("control"), {"rate_hz"})
    rate = control.get("rate_hz", 20)
    if not isinstance(rate, (int, float)) or not 1 <= rate <= 1000:
        _fail(path, "control.rate_hz", rate, "must be a number between 1 and 1000")

    arm = _mapping(
        path,
        "arm",
        doc.get("arm"),
        {"backend", "port", "calibration_dir", "id", "max_step_deg", "hold_s", "io_timeout_ms"},
    )
    arm.setdefault("backend", "sim")
    if arm["backend"] not in ARM_BACKENDS:
        _fail(path, "arm.backend", arm["backend"], f"must be one of {ARM_BACKENDS}")
    camera = _mapping(
        path,
        "camera",
        doc.get("camera"),
        {"backend", "serial", "extrinsics", "width", "height", "fps", "timeout_ms", "hold_s", "wrist"},
    )
    camera.setdefault("backend", "sim")
    if camera["backend"] not in CAMERA_BACKENDS:
        _fail(path, "camera.backend", camera["backend"], f"must be one of {CAMERA_BACKENDS}")
    for section, key in ((arm, "calibration_dir"), (camera, "extrinsics")):
        if key in section:
            section[key] = _resolve(path, section[key])
    if "calibration_dir" in arm and not Path(arm["calibration_dir"]).is_dir():
        _fail(path, "arm.calibration_dir", arm["calibration_dir"], "directory not found")
    for key in ("max_step_deg", "hold_s"):
        if key in arm and (not isinstance(arm[key], (int, float)) or arm[key] <= 0):
            _fail(path, f"arm.{key}", arm[key], "must be a positive number")
    # camera.extrinsics is checked when the camera connects: a missing file there is one of the
    # things `run` lists as missing (it comes from calibration), not a malformed map.

    energy = doc.get("energy", "rapl-psys")
    if energy not in ENERGY_SOURCES:
        _fail(path, "energy", energy, f"must be one of {ENERGY_SOURCES}")

    raw = doc.get("workloads")
    if not isinstance(raw, dict) or "barrier" not in raw:
        _fail(path, "workloads", raw, "a mapping with at least 'barrier' is required")
    workloads = {}
    for name, spec in raw.items():
        key = f"workloads.{name}"
        if name not in WORKLOADS:
            _fail(path, key, spec, f"unknown workload; known: {WORKLOADS}")
        spec = _mapping(path, key, spec, {"device", "cadence", "fallback", "options"})
        if "device" not in spec or "cadence" not in spec:
            _fail(path, key, spec, "needs 'device' and 'cadence'")
        fallback = spec.get("fallback", [])
        if not isinstance(fallback, list):
            _fail(path, f"{key}.fallback", fallback, "must be a list of devices")
        options = spec.get("options", {}) or {}
        if not isinstance(options, dict):
            _fail(path, f"{key}.options", options, "must be a mapping")
        options = {k: _resolve(path, v) if k in PATH_OPTIONS else v for k, v in options.items()}
        workloads[name] = WorkloadSpec(
            name,
            _device(path, f"{key}.device", spec["device"]),
            _cadence(path, f"{key}.cadence", spec["cadence"]),
            tuple(_device(path, f"{key}.fallback[{i}]", d) for i, d in enumerate(fallback)),
            options,
        )
    if workloads["barrier"].cadence.kind != "step":
        _fail(
            path,
            "workloads.barrier.cadence",
            str(workloads["barrier"].cadence),
            "the barrier runs every step",
        )

    shield_raw = doc.get("shield") or {}
    if not isinstance(shield_raw, dict):
        _fail(path, "shield", shield_raw, "expected a mapping")
    shield_raw = {"dt": 1.0 / rate, **shield_raw}
    if arm["backend"] == "so101":
        # The command box is the arm's own step bound, so that what the shield certifies is what
        # the arm's step guard lets through (it never has to clip a certified command).
        step = arm.get("max_step_deg", 4.0)
        if not (isinstance(step, (int, float)) and 0 < step <= 30):
            _fail(path, "arm.max_step_deg", step, "must be a number of degrees in (0, 30]")
        box = math.radians(step) * rate
        limit = shield_raw.get("command_limit")
        shield_raw["command_limit"] = box if not isinstance(limit, (int, float)) else min(limit, box)
    try:
        shield = ShieldConfig.from_dict(shield_raw, where=f"{path}: shield")
    except ValueError as exc:
        raise DeviceMapError(str(exc)) from None
    sections = {}
    for key, cls in (("recovery", RecoveryConfig), ("uncertainty", UncertaintyConfig)):
        raw = doc.get(key)
        if raw is not None and not isinstance(raw, dict):
            _fail(path, key, raw, "expected a mapping")
        try:
            sections[key] = cls.from_dict(
                {"enabled": True, **raw} if raw is not None else {"enabled": False}, where=f"{path}: {key}"
            )
        except ValueError as exc:
            raise DeviceMapError(str(exc)) from None

    server = _mapping(path, "server", doc.get("server"), {"host", "port", "token_env", "max_streams", "docs"})
    server.setdefault("host", "127.0.0.1")
    server.setdefault("port", 8000)
    server.setdefault("max_streams", 8)
    server.setdefault("docs", False)
    if type(server["port"]) is not int or not 0 <= server["port"] <= 65535:
        _fail(path, "server.port", server["port"], "must be an integer port")
    if type(server["max_streams"]) is not int or not 1 <= server["max_streams"] <= 1000:
        _fail(path, "server.max_streams", server["max_streams"], "must be an integer from 1 to 1000")
    if type(server["docs"]) is not bool:
        _fail(path, "server.docs", server["docs"], "must be true or false")
    if not isinstance(server["host"], str):
        _fail(path, "server.host", server["host"], "must be a host name or address")
    if "token_env" in server and not isinstance(server["token_env"], str):
        _fail(path, "server.token_env", server["token_env"], "must be the name of an environment variable")
    return DeviceMap(
        path,
        float(rate),
        arm,
        camera,
        energy,
        workloads,
        shield,
        server,
        sections["recovery"],
        sections["uncertainty"],
    )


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
        return {"CPU": _cpu_name()}, "OpenVINO is not installed; only CPU is known"
    core = ov.Core()
    out = {}
    for d in core.available_devices:
        try:
            out[d] = str(core.get_property(d, "FULL_DEVICE_NAME"))
        except Exception:  # a plugin that cannot describe itself is still usable
            out[d] = d
    return out, ""


def _cpu_name() -> str:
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
