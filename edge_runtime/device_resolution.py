"""Which device runs each workload on this machine: the device map's request, or the first of its
fallbacks that OpenVINO reports here."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .device_map import DeviceMap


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
