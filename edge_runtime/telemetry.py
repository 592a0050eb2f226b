"""Loop telemetry: bounded latency histograms, counters, events and two time series.

Everything is preallocated or bounded (ring buffers, deques with maxlen), so a long run does not
grow memory, and recording from the 20 Hz path costs a few array writes: no I/O, no logging.
Readers (status server, console) take a `snapshot()` under the lock.

The step series holds one row per control step (`SERIES_COLUMNS`); the history holds one row per
`history_every_s` of percentiles and power (`HISTORY_COLUMNS`), sampled by the readers, never by
the loop, so that the percentile arithmetic stays off the control path.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .shield.hazard_input import row_margin

# Prometheus histogram bucket upper bounds (ms).
BUCKETS_MS = (0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 25.0, 50.0, 100.0, 250.0, 500.0, 1000.0, 2500.0)


class LatencyHistogram:
    """The last `window` samples for percentiles, plus cumulative bucket counts and sum."""

    def __init__(self, window: int = 4096) -> None:
        self._ring = np.zeros(window)
        self._n = 0
        self.count = 0
        self.total_ms = 0.0
        self.buckets = np.zeros(len(BUCKETS_MS) + 1, dtype=np.int64)
        self._edges = np.array(BUCKETS_MS)

    def add(self, ms: float) -> None:
        self._ring[self._n % self._ring.size] = ms
        self._n += 1
        self.count += 1
        self.total_ms += ms
        self.buckets[int(np.searchsorted(self._edges, ms))] += 1

    def percentiles(self) -> tuple[float, float]:
        n = min(self._n, self._ring.size)
        if n == 0:
            return float("nan"), float("nan")
        p50, p99 = np.percentile(self._ring[:n], (50, 99))
        return float(p50), float(p99)

    def summary(self) -> dict:
        p50, p99 = self.percentiles()
        return {"p50_ms": p50, "p99_ms": p99, "count": self.count, "total_ms": self.total_ms}


MAX_H_ROWS = 8  # barrier rows kept per step (the SO-101 has five guards and one hazard)
SERIES_COLUMNS = (
    "t_s",
    "period_ms",
    "jitter_ms",
    "barrier_ms",
    "min_h_m",
    "margin_m",
    *(f"h{i}_m" for i in range(MAX_H_ROWS)),
    "hazard_x_m",
    "hazard_y_m",
    "hazard_z_m",
    "true_x_m",
    "true_y_m",
    "true_z_m",
    "interventions",
    "holds",
    "recoveries",
    "chunks_late",
    "episode",
)
_COL = {name: i for i, name in enumerate(SERIES_COLUMNS)}
HISTORY_WORKLOADS = ("barrier", "flow", "policy", "step")
HISTORY_COLUMNS = (
    "t_s",
    *(f"{w}_{q}_ms" for w in HISTORY_WORKLOADS for q in ("p50", "p99")),
    "power_w",
)


@dataclass(frozen=True)
class Event:
    t: float
    kind: str  # e.g. "hold", "overrun", "chunk_late", "fault"
    workload: str
    detail: str


class Telemetry:
    def __init__(
        self,
        series_len: int = 1200,
        events_len: int = 256,
        history_len: int = 1200,
        history_every_s: float = 0.5,
        clock=time.time,
    ) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self.started = clock()
        self.latency: dict[str, LatencyHistogram] = {}
        self.counters: dict[str, int] = {
            "steps": 0,
            "episodes": 0,
            "overruns": 0,
            "interventions": 0,
            "infeasible": 0,
            "holds": 0,
            "collisions": 0,
            "contacts": 0,
            "successes": 0,
            "chunks": 0,
            "policy_errors": 0,  # calls that raised or timed out: no chunk, no server timing
            "chunks_late": 0,
            "recoveries": 0,
        }
        self.events: deque[Event] = deque(maxlen=events_len)
        self.event_counts: dict[str, int] = {}
        self._series = np.full((series_len, len(SERIES_COLUMNS)), np.nan)
        self._rows = 0
        self.history: deque[tuple] = deque(maxlen=history_len)
        self.history_every_s = history_every_s
        self._power_w = float("nan")
        self.h_rows: tuple[str, ...] = ()
        self.shield_margin_m = 0.0
        self.deadlines: dict[str, float] = {}
        self.episode: dict = {}
        self._episode_index = float("nan")
        self.finished: deque[dict] = deque(maxlen=500)
        self.summary: dict | None = None
        self.workload_energy_j: dict[str, float] = {}
        self.state = "starting"
        # What the run is doing before its loop steps (`phase`), and how long each phase took until
        # the first step (`startup_s`): a newcomer sees why the arm has not moved yet.
        self.phase = "starting"
        self._phase_t = self._clock()
        self.startup_s: dict[str, float] = {}
        self.first_step_s: float | None = None
        self.launch_s = 0.0  # from the process's start to this object: imports and arguments
        self.devices: dict[str, dict] = {}
        self.energy: dict = {"available": False, "reason": "not measured yet"}
        self.hazard: dict = {}
        self.jitter = LatencyHistogram()

    def record_latency(self, workload: str, ms: float) -> None:
        with self._lock:
            hist = self.latency.get(workload)
            if hist is None:
                hist = self.latency[workload] = LatencyHistogram()
            hist.add(ms)

    def count(self, name: str, by: int = 1) -> None:
        with self._lock:
            self.counters[name] = self.counters.get(name, 0) + by

    def event(self, kind: str, workload: str, detail: str) -> None:
        with self._lock:
            self.events.append(Event(time.time(), kind, workload, detail))
            self.event_counts[kind] = self.event_counts.get(kind, 0) + 1

    def step(
        self,
        jitter_ms: float,
        barrier_ms: float,
        min_h: float,
        hazard_center,
        corrected: bool,
        hazard_radius: float = 0.0,
        period_ms: float = float("nan"),
        h=None,
    ) -> None:
        """One control step's numbers, in one lock acquisition (one row written in place)."""
        with self._lock:
            c = self.counters
            c["steps"] += 1
            c["interventions"] += int(corrected)
            self.jitter.add(abs(jitter_ms))
            x, y, z = float(hazard_center[0]), float(hazard_center[1]), float(hazard_center[2])
            self.hazard = {"center": [x, y, z], "min_h_m": float(min_h), "radius_m": float(hazard_radius)}
            row = self._series[self._rows % self._series.shape[0]]
            self._rows += 1
            row[:] = np.nan
            row[0] = self._clock() - self.started
            row[1], row[2], row[3], row[4] = period_ms, jitter_ms, barrier_ms, min_h
            row[5] = row_margin(self.shield_margin_m, hazard_radius)
            if h is not None:
                n = min(len(h), MAX_H_ROWS)
                row[6 : 6 + n] = h[:n]
            i = _COL["hazard_x_m"]
            row[i], row[i + 1], row[i + 2] = x, y, z
            i = _COL["interventions"]
            row[i], row[i + 1], row[i + 2], row[i + 3] = (
                c["interventions"],
                c["holds"],
                c["recoveries"],
                c["chunks_late"],
            )
            row[-1] = self._episode_index

    def mark_truth(self, position) -> None:
        """The simulator's true hazard position for the step just recorded."""
        with self._lock:
            if self._rows:
                row = self._series[(self._rows - 1) % self._series.shape[0]]
                i = _COL["true_x_m"]
                row[i], row[i + 1], row[i + 2] = position[0], position[1], position[2]

    def start_episode(self, info: dict) -> None:
        with self._lock:
            self.episode = dict(info)
            self._episode_index = float(info.get("index", np.nan))

    def finish_episode(self, summary: dict) -> None:
        with self._lock:
            self.finished.append(dict(summary))

    def set_power(self, watts: float, workload_energy_j: dict[str, float]) -> None:
        """Package power over the last interval and energy per workload so far (from RAPL)."""
        with self._lock:
            self._power_w = float(watts)
            self.workload_energy_j = dict(workload_energy_j)

    def busy_ms(self) -> dict[str, float]:
        """Total time spent in each workload so far (the weights of energy attribution)."""
        with self._lock:
            return {k: h.total_ms for k, h in self.latency.items()}

    def enter_phase(self, phase: str) -> None:
        """The run moves on to `phase` ("making scene", "fitting hazard", "running", ...); until the
        first step, the time spent in the phase before is added to `startup_s`."""
        with self._lock:
            now = self._clock()
            if self.first_step_s is None:
                self.startup_s[self.phase] = self.startup_s.get(self.phase, 0.0) + now - self._phase_t
                if phase == "running":
                    self.first_step_s = now - self.started
            self.phase, self._phase_t = phase, now

    def set(self, **fields) -> None:
        with self._lock:
            for k, v in fields.items():
                setattr(self, k, v)

    def _sample_history(self) -> None:
        """Append one history row when `history_every_s` has passed (called by readers)."""
        now = self._clock() - self.started
        if self.history and now - self.history[-1][0] < self.history_every_s:
            return
        row = [now]
        for w in HISTORY_WORKLOADS:
            hist = self.latency.get(w)
            row += hist.percentiles() if hist is not None else (float("nan"), float("nan"))
        row.append(self._power_w)
        self.history.append(tuple(row))

    def series_rows(self, last: int) -> list[list[float]]:
        with self._lock:
            return self._series_rows(last)

    def _series_rows(self, last: int) -> list[list[float]]:
        cap = self._series.shape[0]
        n = min(self._rows, cap, last)
        idx = [(self._rows - n + k) % cap for k in range(n)]
        return self._series[idx].tolist()

    def snapshot(self, series_last: int = 200, history_last: int = 240) -> dict:
        import psutil

        with self._lock:
            self._sample_history()
            j50, j99 = self.jitter.percentiles()
            return {
                "state": self.state,
                "phase": self.phase,
                "startup": {
                    "first_step_s": None if self.first_step_s is None else self.launch_s + self.first_step_s,
                    "phases_s": {"imports": self.launch_s, **self.startup_s},
                },
                "uptime_s": self._clock() - self.started,
                "devices": dict(self.devices),
                "latency": {k: h.summary() for k, h in self.latency.items()},
                "jitter": {"p50_ms": j50, "p99_ms": j99},
                "counters": dict(self.counters),
                "events": {
                    "counts": dict(self.event_counts),
                    "recent": [e.__dict__ for e in list(self.events)[-20:]],
                },
                "energy": {**self.energy, "workload_j": dict(self.workload_energy_j)},
                "hazard": dict(self.hazard),
                "memory": {"rss_bytes": psutil.Process().memory_info().rss},
                "episode": dict(self.episode),
                "finished": list(self.finished),
                "summary": self.summary,
                "h_rows": list(self.h_rows),
                "deadlines": dict(self.deadlines),
                "series": {"columns": list(SERIES_COLUMNS), "rows": self._series_rows(series_last)},
                "history": {
                    "columns": list(HISTORY_COLUMNS),
                    "rows": [list(r) for r in list(self.history)[-history_last:]],
                },
            }

    def histograms(self) -> dict[str, tuple[np.ndarray, float, int]]:
        with self._lock:
            return {k: (h.buckets.copy(), h.total_ms, h.count) for k, h in self.latency.items()}
