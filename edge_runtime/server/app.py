"""FastAPI status service, in-process with the loop.

GET /status   JSON snapshot (schema in the README)
GET /metrics  Prometheus text exposition
GET /events   server-sent events: one snapshot every `interval` seconds
GET /camera.jpg  the frame the hazard tracker read last, with the hazard estimate and the guard
      ellipsoids drawn on it (404 before there is one)
GET /         the dashboard page (uPlot charts, served from the package: no CDN)
GET /static/  the page's script and style sheet
POST /control/stop (the arm halts, holding its last safe command) and /control/resume
      need `Authorization: Bearer <token>`

Control comes before telemetry. The control endpoints run on the event loop itself (never queued
behind telemetry requests in the thread pool) and only set flags the loop reads at its next step.
A snapshot is built at most once per `interval` and shared by every reader, so the loop's
telemetry lock is taken at the same rate whatever the number of clients; stream clients are
capped (`max_streams`, 503 past it). The OpenAPI pages (/docs, /openapi.json) are off unless
`docs=True`.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from fastapi import FastAPI, Header, HTTPException, Query
from fastapi.responses import FileResponse, PlainTextResponse, Response, StreamingResponse

from ..telemetry import BUCKETS_MS, Telemetry

if TYPE_CHECKING:
    from .scene_view import SceneView

STATIC = Path(__file__).resolve().parent / "static"
STATIC_FILES = {"uPlot.iife.min.js": "text/javascript", "uPlot.min.css": "text/css"}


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
    if energy.get("workload_j"):
        lines += ["# TYPE edge_runtime_workload_energy_joules_total counter"]
        for workload, joules in sorted(energy["workload_j"].items()):
            lines.append(f'edge_runtime_workload_energy_joules_total{{workload="{workload}"}} {joules}')
    history = snap["history"]
    if history["rows"]:
        power = history["rows"][-1][history["columns"].index("power_w")]
        if power is not None and math.isfinite(power):
            lines += ["# TYPE edge_runtime_power_watts gauge", f"edge_runtime_power_watts {power}"]
    lines += [
        "# TYPE edge_runtime_episode gauge",
        f"edge_runtime_episode {snap['episode'].get('index', -1)}",
    ]
    lines += _latest_step_gauges(snap)
    return "\n".join(lines) + "\n"


def _latest_step_gauges(snap: dict) -> list[str]:
    """Gauges of the newest control step: h per guard, margin, period, hazard estimate and truth."""
    rows = snap["series"]["rows"]
    if not rows:
        return []
    row = dict(zip(snap["series"]["columns"], rows[-1], strict=True))

    def ok(v) -> bool:
        return v is not None and math.isfinite(v)

    lines = []
    guards = [(name, row[f"h{i}_m"]) for i, name in enumerate(snap["h_rows"]) if f"h{i}_m" in row]
    if any(ok(v) for _, v in guards):
        lines.append("# TYPE edge_runtime_barrier_h_meters gauge")
        lines += [f'edge_runtime_barrier_h_meters{{guard="{g}"}} {v}' for g, v in guards if ok(v)]
    for name, key in (("barrier_margin_meters", "margin_m"), ("loop_period_ms", "period_ms")):
        if ok(row[key]):
            lines += [f"# TYPE edge_runtime_{name} gauge", f"edge_runtime_{name} {row[key]}"]
    position = [
        (source, axis, row[f"{prefix}_{axis}_m"])
        for source, prefix in (("estimate", "hazard"), ("true", "true"))
        for axis in "xyz"
    ]
    if any(ok(v) for *_, v in position):
        lines.append("# TYPE edge_runtime_hazard_position_meters gauge")
        lines += [
            f'edge_runtime_hazard_position_meters{{source="{src}",axis="{ax}"}} {v}'
            for src, ax, v in position
            if ok(v)
        ]
    return lines


class SharedSnapshot:
    """`build()` at most once per `max_age_s`, whatever the number of readers: every client of
    /status, /events and /metrics gets the same text."""

    def __init__(
        self, build: Callable[[], str], max_age_s: float, clock: Callable[[], float] = time.monotonic
    ):
        self._build, self.max_age_s, self._clock = build, max_age_s, clock
        self._text, self._at = "", -math.inf
        self._lock = threading.Lock()
        self.builds = 0

    def get(self) -> str:
        with self._lock:
            now = self._clock()
            if now - self._at >= self.max_age_s:
                self._text, self._at = self._build(), now
                self.builds += 1
            return self._text


class StreamSlots:
    """At most `capacity` open event streams (taken and released on the event loop's thread)."""

    def __init__(self, capacity: int) -> None:
        self.capacity, self.open = capacity, 0

    @property
    def full(self) -> bool:
        return self.open >= self.capacity

    def take(self) -> bool:
        if self.full:
            return False
        self.open += 1
        return True

    def release(self) -> None:
        self.open -= 1


class StreamGate:
    """ASGI middleware: a stream request past the cap gets its 503 here, before routing, request
    models and exception handlers, so a crowd of them costs the server as little as possible."""

    BODY = b'{"detail":"event streams are at their cap (server.max_streams)"}'

    def __init__(self, app, slots: StreamSlots) -> None:
        self.app, self.slots = app, slots

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http" and scope["path"] == "/events" and self.slots.full:
            headers = [(b"content-type", b"application/json"), (b"retry-after", b"5")]
            await send({"type": "http.response.start", "status": 503, "headers": headers})
            await send({"type": "http.response.body", "body": self.BODY})
            return
        await self.app(scope, receive, send)


class _CountedStream(StreamingResponse):
    """A stream that gives its slot back however it ends (done, client gone, server stopping)."""

    def __init__(self, body, release: Callable[[], None]) -> None:
        super().__init__(body, media_type="text/event-stream")
        self._release = release

    async def __call__(self, scope, receive, send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self._release()


def bearer_token(authorization: str | None) -> bytes | None:
    """The token of an `Authorization: Bearer <token>` header, or None for anything else (no
    header, another scheme, no token, non-ASCII bytes)."""
    if authorization is None:
        return None
    scheme, _, given = authorization.partition(" ")
    if scheme.lower() != "bearer" or not given or given != given.strip():  # RFC 7235: any case
        return None
    try:
        return given.encode("ascii")
    except UnicodeEncodeError:
        return None


def create_app(
    tel: Telemetry,
    token: str | None,
    on_stop: Callable[[], None],
    on_resume: Callable[[], None],
    interval: float = 0.5,
    max_streams: int = 8,
    docs: bool = False,
    scene: SceneView | None = None,
) -> FastAPI:
    app = FastAPI(
        title="edge-runtime",
        docs_url="/docs" if docs else None,
        redoc_url=None,
        openapi_url="/openapi.json" if docs else None,
    )
    status_text = SharedSnapshot(lambda: json.dumps(_clean(tel.snapshot())), interval / 2)
    metrics_text = SharedSnapshot(lambda: prometheus_text(tel), interval / 2)
    slots = StreamSlots(max_streams)
    app.state.stream_slots = slots
    app.add_middleware(StreamGate, slots=slots)
    app.state.status_snapshot = status_text
    app.state.metrics_text = metrics_text
    _status_routes(app, status_text, metrics_text, slots, max_streams, interval)
    _page_routes(app, scene)
    _control_routes(app, token.encode() if token else None, on_stop, on_resume)
    return app


def _status_routes(
    app: FastAPI,
    status_text: SharedSnapshot,
    metrics_text: SharedSnapshot,
    slots: StreamSlots,
    max_streams: int,
    interval: float,
) -> None:
    """/status (JSON), /metrics (Prometheus) and /events (the status as server-sent events)."""

    @app.get("/status")
    async def status() -> Response:
        return Response(status_text.get(), media_type="application/json")

    @app.get("/metrics", response_class=PlainTextResponse)
    async def metrics() -> str:
        return metrics_text.get()

    @app.get("/events")
    async def events(limit: int = Query(0, ge=0, le=1_000_000)) -> StreamingResponse:
        if not slots.take():
            raise HTTPException(
                503,
                f"{max_streams} event streams are open (server.max_streams)",
                headers={"Retry-After": "5"},
            )

        async def stream():
            sent = 0
            while limit <= 0 or sent < limit:
                yield f"data: {status_text.get()}\n\n"
                sent += 1
                await asyncio.sleep(interval)

        return _CountedStream(stream(), slots.release)


def _page_routes(app: FastAPI, scene: SceneView | None) -> None:
    """The dashboard, its static files and the camera panel's image."""

    @app.get("/camera.jpg", responses={200: {"content": {"image/jpeg": {}}}, 404: {}})
    def camera() -> Response:
        # a plain def: drawing and encoding run in the thread pool, not on the event loop
        image = scene.image() if scene is not None else None
        if image is None:
            raise HTTPException(
                404, "no camera frame yet: the run has not measured the hazard on a camera (flow tracking)"
            )
        headers = {
            "Cache-Control": "no-store",
            "X-Scene-Step": str(image.step),
            "X-Frame-Timestamp": f"{image.frame_timestamp:.3f}",
            "X-Hazards-Drawn": str(image.hazards),
            "X-Guards-Drawn": str(image.guards),
        }
        return Response(image.jpeg, media_type="image/jpeg", headers=headers)

    @app.get("/")
    async def dashboard() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @app.get("/static/{name}", include_in_schema=False)
    async def static(name: str) -> FileResponse:
        path = STATIC / name
        if name not in STATIC_FILES or not path.is_file():
            raise HTTPException(404, f"no static file {name!r}")
        return FileResponse(path, media_type=STATIC_FILES[name])


def _control_routes(
    app: FastAPI, expected: bytes | None, on_stop: Callable[[], None], on_resume: Callable[[], None]
) -> None:
    """Stop and resume, behind the bearer token (none configured: disabled)."""

    def _authorize(authorization: str | None) -> None:
        if expected is None:
            raise HTTPException(403, "control endpoints are disabled: no token configured (server.token_env)")
        given = bearer_token(authorization)
        if given is None or not hmac.compare_digest(given, expected):
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})

    @app.post("/control/stop")
    async def stop(authorization: str | None = Header(default=None)) -> dict:
        _authorize(authorization)
        on_stop()
        return {"ok": True, "state": "halted"}

    @app.post("/control/resume")
    async def resume(authorization: str | None = Header(default=None)) -> dict:
        _authorize(authorization)
        on_resume()
        return {"ok": True, "state": "running"}


class StatusServer:
    """uvicorn in a daemon thread, bound to host:port (127.0.0.1 unless told otherwise), holding at
    most `max_connections` connections (fewer where the open-file limit needs them for the run) and
    closing any that sends no request head within `head_timeout_s` (`connections.py`)."""

    def __init__(
        self,
        app: FastAPI,
        host: str = "127.0.0.1",
        port: int = 8000,
        max_connections: int = 256,
        head_timeout_s: float = 10.0,
    ) -> None:
        import uvicorn

        from .connections import bounded_protocol, connection_cap

        self.max_connections, self.note = connection_cap(max_connections)
        self.config = uvicorn.Config(
            app,
            host=host,
            port=port,
            log_level="warning",
            access_log=False,
            http=bounded_protocol(self.max_connections, head_timeout_s),
            # asyncio accepts up to `backlog` sockets before any of them is handed to the protocol
            # (which closes the surplus): a small one bounds the descriptors a storm can take.
            backlog=max(8, self.max_connections // 4),
        )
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
