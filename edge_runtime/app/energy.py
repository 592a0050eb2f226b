"""Energy from the RAPL `psys` zone (platform total) under /sys/class/powercap.

The zone is found by its `name` file, never by index (the index of psys differs between
machines). Counters wrap at `max_energy_range_uj`. Energy per invocation is reported above a
measured idle floor. When the counter cannot be read, the reason is reported instead of a number.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

POWERCAP_ROOT = Path("/sys/class/powercap")


class EnergyUnavailable(RuntimeError):
    """RAPL cannot be read here; str(exc) says why (absent, no permission, malformed)."""


@dataclass(frozen=True)
class RaplZone:
    path: Path
    name: str
    max_range_uj: int

    def read_uj(self) -> int:
        f = self.path / "energy_uj"
        try:
            return int(f.read_text().strip())
        except PermissionError:
            raise EnergyUnavailable(
                f"no permission to read {f} (root-only on current kernels; run as root or "
                f"grant read access, e.g. `sudo chmod o+r {f}`)"
            ) from None
        except (OSError, ValueError) as exc:
            raise EnergyUnavailable(f"cannot read {f}: {exc}") from None


def find_zone(name: str = "psys", root: str | os.PathLike = POWERCAP_ROOT) -> RaplZone:
    """The powercap zone whose `name` file says `name` (searched at any depth)."""
    root = Path(root)
    if not root.is_dir():
        raise EnergyUnavailable(f"RAPL absent: {root} does not exist")
    seen = []
    for name_file in sorted(root.glob("**/name")):
        try:
            zone_name = name_file.read_text().strip()
        except OSError:
            continue
        seen.append(zone_name)
        if zone_name != name:
            continue
        zone = name_file.parent
        try:
            max_range = int((zone / "max_energy_range_uj").read_text().strip())
        except PermissionError:
            raise EnergyUnavailable(f"no permission to read {zone / 'max_energy_range_uj'}") from None
        except (OSError, ValueError) as exc:
            raise EnergyUnavailable(f"RAPL zone {zone} has no usable max_energy_range_uj: {exc}") from None
        rz = RaplZone(zone, zone_name, max_range)
        rz.read_uj()  # fail now, with the reason, rather than in the loop
        return rz
    listing = ", ".join(sorted(set(seen))) or "none"
    raise EnergyUnavailable(f"RAPL absent: no zone named {name!r} under {root} (zones: {listing})")


@dataclass(frozen=True)
class EnergyReading:
    joules: float
    seconds: float

    @property
    def watts(self) -> float:
        return self.joules / self.seconds if self.seconds > 0 else float("nan")


class EnergyMeter:
    """Differences of one zone's counter, with wraparound."""

    def __init__(self, zone: RaplZone, clock: Callable[[], float] = time.monotonic) -> None:
        self.zone = zone
        self.clock = clock
        self.idle_w: float | None = None

    def sample(self) -> tuple[float, int]:
        return self.clock(), self.zone.read_uj()

    def between(self, a: tuple[float, int], b: tuple[float, int]) -> EnergyReading:
        """Energy from sample a to sample b; one wrap of the counter is undone."""
        delta = b[1] - a[1]
        if delta < 0:
            delta += self.zone.max_range_uj + 1
        return EnergyReading(delta * 1e-6, b[0] - a[0])

    def measure_idle(self, seconds: float = 2.0, sleep: Callable[[float], None] = time.sleep) -> float:
        a = self.sample()
        sleep(seconds)
        self.idle_w = self.between(a, self.sample()).watts
        return self.idle_w

    def per_invocation(self, fn: Callable[[], object], repeats: int) -> dict:
        """Isolated invocations back to back: energy and mean power above the idle floor."""
        if self.idle_w is None:
            raise RuntimeError("measure_idle() must run before per_invocation()")
        a = self.sample()
        for _ in range(repeats):
            fn()
        r = self.between(a, self.sample())
        above = r.joules - self.idle_w * r.seconds
        return {
            "energy_j": above / repeats,
            "power_w": above / r.seconds if r.seconds > 0 else float("nan"),
            "idle_w": self.idle_w,
            "seconds": r.seconds,
            "repeats": repeats,
        }


def open_meter(
    source: str = "rapl-psys", root: str | os.PathLike = POWERCAP_ROOT
) -> tuple[EnergyMeter | None, str]:
    """(meter, "") or (None, reason). `source` is "rapl-psys" or "none"."""
    if source == "none":
        return None, "energy disabled in the device map (energy: none)"
    if source != "rapl-psys":
        return None, f"unknown energy source {source!r}"
    try:
        return EnergyMeter(find_zone("psys", root)), ""
    except EnergyUnavailable as exc:
        return None, str(exc)


class PowerSampler:
    """Package power over time and energy per workload, for the dashboard and /metrics.

    Every `period_s` (in its own thread, never on the control path) it reads the counter, turns
    the interval into watts and splits the energy above the idle floor among the workloads by
    the time each spent busy in that interval (the telemetry's latency totals). That split is an
    attribution, not a measurement: RAPL psys sees the whole platform, not one workload.
    """

    def __init__(self, meter: EnergyMeter, telemetry, period_s: float = 1.0) -> None:
        self.meter, self.tel, self.period_s = meter, telemetry, period_s
        self.workload_j: dict[str, float] = {}
        self._last = meter.sample()
        self._busy = dict(telemetry.busy_ms())
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def tick(self) -> float:
        """One interval: publish its power (W) and the per-workload totals; returns the power."""
        now = self.meter.sample()
        reading = self.meter.between(self._last, now)
        self._last = now
        busy = self.tel.busy_ms()
        spent = {k: v - self._busy.get(k, 0.0) for k, v in busy.items() if v > self._busy.get(k, 0.0)}
        self._busy = dict(busy)
        above = max(0.0, reading.joules - (self.meter.idle_w or 0.0) * reading.seconds)
        total = sum(spent.values())
        for name, ms in spent.items():
            self.workload_j[name] = self.workload_j.get(name, 0.0) + above * ms / total
        self.tel.set_power(reading.watts, self.workload_j)
        return reading.watts

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.tick()
            except EnergyUnavailable as exc:  # the counter went away mid-run: say so, stop sampling
                self.tel.set(energy={"available": False, "reason": str(exc)})
                return

    def start(self) -> PowerSampler:
        self._thread = threading.Thread(target=self._run, name="power-sampler", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
