"""FastAPI status service, in-process with the loop.

GET /status   JSON snapshot (schema in the README)
GET /metrics  Prometheus text exposition
GET /events   server-sent events: one snapshot every `interval` seconds
GET /         the dashboard page
POST /control/stop (the arm halts, holding its last safe command) and /control/resume
      need `Authorization: Bearer <token>`
"""

from __future__ import annotations

import asyncio
import hmac
import json
import math
import threading
from collections.abc import Callable
from pathlib import Path

from fastapi import FastAPI, Header, HTTPException
from fastapi.responses import FileResponse, PlainTextResponse, StreamingResponse

from ..telemetry import BUCKETS_MS, Telemetry

STATIC = Path(__file__).resolve().parent / "static"


def _clean(obj):
    """JSON without NaN/inf (browsers' JSON.parse rejects them): they become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def prometheus_text(tel: Telemetry) -> str:
    snap = tel.snapshot()
    lines = []
    for name, value in snap["counters"].items():
        lines += [f"# TYPE edge_runtime_{name}_total counter", f"edge_runtime_{name}_total {value}"]
    lines += ["# TYPE edge_runtime_events_total counter"]
    for kind, value in snap["events"]["counts"].items():
        lines.append(f'edge_runtime_events_total{{kind="{kind}"}} {value}')
    lines += ["# TYPE edge_runtime_latency_ms histogram"]
    for workload, (buckets, total, count) in tel.histograms().items():
        cumulative = 0
        for edge, n in zip((*BUCKETS_MS, math.inf), buckets, strict=True):
            cumulative += int(n)
            le = "+Inf" if math.isinf(edge) else repr(edge)
            lines.append(f'edge_runtime_latency_ms_bucket{{workload="{workload}",le="{le}"}} {cumulative}')
        lines.append(f'edge_runtime_latency_ms_sum{{workload="{workload}"}} {total}')
        lines.append(f'edge_runtime_latency_ms_count{{workload="{workload}"}} {count}')
    lines += [
        "# TYPE edge_runtime_resident_memory_bytes gauge",
        f"edge_runtime_resident_memory_bytes {snap['memory']['rss_bytes']}",
    ]
    j99 = snap["jitter"]["p99_ms"]
    if j99 is not None and math.isfinite(j99):
        lines += ["# TYPE edge_runtime_jitter_p99_ms gauge", f"edge_runtime_jitter_p99_ms {j99}"]
    energy = snap["energy"]
    if energy.get("available") and energy.get("energy_j") is not None:
        lines += [
            "# TYPE edge_runtime_energy_joules_total counter",
            f"edge_runtime_energy_joules_total {energy['energy_j']}",
        ]
    return "\n".join(lines) + "\n"


def create_app(
    tel: Telemetry,
    token: str | None,
    on_stop: Callable[[], None],
    on_resume: Callable[[], None],
    interval: float = 0.5,
) -> FastAPI:
    app = FastAPI(title="edge-runtime", docs_url="/docs")

    def _authorize(authorization: str | None) -> None:
        if not token:
            raise HTTPException(403, "control endpoints are disabled: no token configured (server.token_env)")
        given = (authorization or "").removeprefix("Bearer ").strip()
        if not hmac.compare_digest(given, token):
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})

    @app.get("/status")
    def status() -> dict:
        return _clean(tel.snapshot())

    @app.get("/metrics", response_class=PlainTextResponse)
    def metrics() -> str:
        return prometheus_text(tel)

    @app.get("/events")
    async def events(limit: int = 0) -> StreamingResponse:
        async def stream():
            sent = 0
            while limit <= 0 or sent < limit:
                yield f"data: {json.dumps(_clean(tel.snapshot()))}\n\n"
                sent += 1
                await asyncio.sleep(interval)

        return StreamingResponse(stream(), media_type="text/event-stream")

    @app.get("/")
    def dashboard() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @app.post("/control/stop")
    def stop(authorization: str | None = Header(default=None)) -> dict:
        _authorize(authorization)
        on_stop()
        return {"ok": True, "state": "halted"}

    @app.post("/control/resume")
    def resume(authorization: str | None = Header(default=None)) -> dict:
        _authorize(authorization)
        on_resume()
        return {"ok": True, "state": "running"}

    return app


class StatusServer:
    """uvicorn in a daemon thread, bound to host:port (127.0.0.1 unless told otherwise)."""

    def __init__(self, app: FastAPI, host: str = "127.0.0.1", port: int = 8000) -> None:
        import uvicorn

        self.config = uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False)
        self.server = uvicorn.Server(self.config)
        self.thread = threading.Thread(target=self.server.run, name="status-server", daemon=True)

    def start(self, timeout: float = 5.0) -> None:
        self.thread.start()
        import time

        t0 = time.monotonic()
        while not self.server.started:
            if not self.thread.is_alive():
                raise OSError(f"status server could not bind {self.config.host}:{self.config.port}")
            if time.monotonic() - t0 > timeout:
                raise OSError("status server did not start in time")
            time.sleep(0.02)

    @property
    def port(self) -> int:
        sock = self.server.servers[0].sockets[0]
        return int(sock.getsockname()[1])

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=5.0)
