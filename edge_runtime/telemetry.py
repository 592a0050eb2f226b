"""Loop telemetry: bounded latency histograms, counters, events and a short time series.

Everything is preallocated or bounded (ring buffers, deques with maxlen), so a long run does not
grow memory, and recording from the 20 Hz path costs a few array writes: no I/O, no logging.
Readers (status server, console) take a `snapshot()` under the lock.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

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
        return {"p50_ms": p50, "p99_ms": p99, "count": self.count}


@dataclass(frozen=True)
class Event:
    t: float
    kind: str  # e.g. "hold", "overrun", "chunk_late", "fault"
    workload: str
    detail: str


class Telemetry:
    def __init__(self, series_len: int = 600, events_len: int = 256) -> None:
        self._lock = threading.Lock()
        self.started = time.time()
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
            "chunks_late": 0,
            "recoveries": 0,
        }
        self.events: deque[Event] = deque(maxlen=events_len)
        self.event_counts: dict[str, int] = {}
        self.series: deque[tuple] = deque(maxlen=series_len)
        self.state = "starting"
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
    ) -> None:
        """One control step's numbers, in one lock acquisition."""
        with self._lock:
            self.counters["steps"] += 1
            self.counters["interventions"] += int(corrected)
            self.jitter.add(abs(jitter_ms))
            c = hazard_center
            self.hazard = {
                "center": [float(c[0]), float(c[1]), float(c[2])],
                "min_h_m": float(min_h),
                "radius_m": float(hazard_radius),
            }
            self.series.append(
                (
                    time.time() - self.started,
                    barrier_ms,
                    float(jitter_ms),
                    float(min_h),
                    float(c[0]),
                    float(c[1]),
                    int(corrected),
                )
            )

    def set(self, **fields) -> None:
        with self._lock:
            for k, v in fields.items():
                setattr(self, k, v)

    def snapshot(self) -> dict:
        import psutil

        with self._lock:
            j50, j99 = self.jitter.percentiles()
            return {
                "state": self.state,
                "uptime_s": time.time() - self.started,
                "devices": dict(self.devices),
                "latency": {k: h.summary() for k, h in self.latency.items()},
                "jitter": {"p50_ms": j50, "p99_ms": j99},
                "counters": dict(self.counters),
                "events": {
                    "counts": dict(self.event_counts),
                    "recent": [e.__dict__ for e in list(self.events)[-20:]],
                },
                "energy": dict(self.energy),
                "hazard": dict(self.hazard),
                "memory": {"rss_bytes": psutil.Process().memory_info().rss},
                "series": [list(s) for s in list(self.series)[-200:]],
            }

    def histograms(self) -> dict[str, tuple[np.ndarray, float, int]]:
        with self._lock:
            return {k: (h.buckets.copy(), h.total_ms, h.count) for k, h in self.latency.items()}
