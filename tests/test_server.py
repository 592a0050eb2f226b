"""The status service: schema, Prometheus text, SSE, tokens, and the dashboard in Chromium."""

import json
import shutil
import socket
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import given
from prometheus_client.parser import text_string_to_metric_families

from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.server.app import SharedSnapshot, StatusServer, bearer_token, create_app
from edge_runtime.server.scene_view import SceneView
from edge_runtime.shield import Ellipsoid
from edge_runtime.telemetry import Telemetry
from hardware.camera import Extrinsics, Intrinsics, RGBDFrame


def _telemetry():
    tel = Telemetry()
    tel.set(state="running", devices={"barrier": {"device": "CPU", "full_name": "x", "note": ""}})
    for i in range(50):
        tel.record_latency("barrier", 0.1 + 0.001 * i)
        tel.step(0.2, 0.1, 0.01 * i, np.array([0.2, 0.01 * i, 0.05]), i % 3 == 0)
    tel.event("hold", "barrier", "TimeoutError")
    return tel


@pytest.fixture
def client():
    flags = {"stop": 0, "resume": 0}
    app = create_app(
        _telemetry(),
        "s3cret",
        lambda: flags.__setitem__("stop", 1),
        lambda: flags.__setitem__("resume", 1),
        interval=0.01,
    )
    return TestClient(app), flags


def test_status_schema(client):
    c, _ = client
    s = c.get("/status").json()
    for key in ("state", "devices", "latency", "jitter", "counters", "events", "energy", "hazard", "memory"):
        assert key in s
    assert (
        s["latency"]["barrier"]["count"] == 50
        and s["latency"]["barrier"]["p99_ms"] > s["latency"]["barrier"]["p50_ms"]
    )
    assert s["memory"]["rss_bytes"] > 10 * 2**20
    assert s["counters"]["interventions"] == 17 and s["hazard"]["center"][0] == pytest.approx(0.2)


def test_metrics_parse_with_prometheus_parser(client):
    c, _ = client
    families = {f.name: f for f in text_string_to_metric_families(c.get("/metrics").text)}
    assert "edge_runtime_latency_ms" in families
    samples = {(s.name, s.labels.get("le")): s.value for s in families["edge_runtime_latency_ms"].samples}
    assert samples[("edge_runtime_latency_ms_count", None)] == 50
    assert samples[("edge_runtime_latency_ms_bucket", "+Inf")] == 50
    assert families["edge_runtime_steps"].samples[0].value == 50


def test_event_stream_sends_snapshots(client):
    c, _ = client
    with c.stream("GET", "/events?limit=2") as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        data = [json.loads(line[6:]) for line in r.iter_lines() if line.startswith("data: ")]
    assert len(data) == 2 and data[0]["state"] == "running"


def test_control_endpoints_need_the_token(client):
    c, flags = client
    assert c.post("/control/stop").status_code == 401
    assert c.post("/control/stop", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert flags["stop"] == 0
    assert c.post("/control/stop", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert c.post("/control/resume", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert flags == {"stop": 1, "resume": 1}
    no_token = TestClient(create_app(Telemetry(), None, lambda: None, lambda: None))
    assert no_token.post("/control/stop", headers={"Authorization": "Bearer x"}).status_code == 403


def _feed_like_a_run(tel, stop: threading.Event, powercap) -> None:
    """Two short episodes of plausible numbers at 20 Hz, and RAPL counters that tick."""
    from edge_runtime.app.energy import EnergyMeter, PowerSampler, find_zone

    guards = ("gripper", "wrist", "forearm_a", "forearm_b", "forearm_c")
    tel.set(
        state="running", h_rows=guards, shield_margin_m=0.01, deadlines={"period_ms": 50, "barrier_ms": 10}
    )
    meter = EnergyMeter(find_zone("psys", powercap))
    meter.idle_w = 3.0
    sampler = PowerSampler(meter, tel)
    uj, i = 0, 0
    while not stop.is_set():
        i += 1
        ep = (i // 40) % 2
        if i % 40 == 1:
            tel.start_episode(
                {
                    "index": ep,
                    "condition": "moving",
                    "scene": ep,
                    "type": "forearm",
                    "placement": "side",
                    "approach": "sweep",
                }
            )
        tel.record_latency("barrier", 0.1 + 0.02 * (i % 10))
        if i % 5 == 0:
            tel.record_latency("flow", 1.0 + 0.1 * (i % 7))
        if i % 10 == 0:
            tel.record_latency("policy", 40.0 + i % 9)
            tel.count("recoveries", int(i % 30 == 0))
        h = 0.02 + 0.01 * np.sin(0.1 * i + np.arange(5))
        x = 0.2 + 0.002 * (i % 40)
        tel.step(
            0.3 * (i % 4),
            0.1 + 0.02 * (i % 10),
            float(h.min()),
            np.array([x, 0.01, 0.05]),
            i % 3 == 0,
            0.004,
            50.0 + 0.3 * (i % 4),
            h,
        )
        tel.mark_truth(np.array([x + 0.003, 0.012, 0.05]))
        if i % 10 == 0:
            uj += 700_000  # 7 W over each half second
            (powercap / "intel-rapl:1" / "energy_uj").write_text(str(uj))
            sampler.tick()
        time.sleep(0.05)


def _chromium():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-background-networking",
        "--disable-component-update",
        "--no-first-run",
        "--window-size=1400,1800",
    ):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)


# Pixels of a chart's canvas that are clearly coloured (series strokes), not white or grey (axes).
INKED = """
const u = window.dashboard.charts[arguments[0]];
const c = u.ctx.canvas, d = u.ctx.getImageData(0, 0, c.width, c.height).data;
let n = 0;
for (let i = 0; i < d.length; i += 4) {
  const mx = Math.max(d[i], d[i + 1], d[i + 2]), mn = Math.min(d[i], d[i + 1], d[i + 2]);
  if (d[i + 3] > 0 && mx - mn > 60) n++;
}
const legend = [...u.root.querySelectorAll(".u-series .u-value")].map(e => e.textContent);
return [u.data[0].length, n, u.series.map(s => s.label), u.axes.map(a => a.label), legend];
"""

# The camera panel's image as the page shows it: its size and its magenta (hazard outline) pixels.
CAMERA = """
const img = document.getElementById("camera-image");
const status = document.getElementById("camera-status").textContent;
if (!img.complete || !img.naturalWidth) return [0, 0, status];
const c = document.createElement("canvas");
c.width = img.naturalWidth; c.height = img.naturalHeight;
const x = c.getContext("2d");
x.drawImage(img, 0, 0);
const d = x.getImageData(0, 0, c.width, c.height).data;
let n = 0;
for (let i = 0; i < d.length; i += 4) if (d[i] > 180 && d[i + 1] < 90 && d[i + 2] > 150) n++;
return [img.naturalWidth, n, status];
"""


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromedriver") is None, reason="Debian chromium-driver not installed")
def test_dashboard_draws_every_chart_in_headless_chromium(tmp_path):
    powercap = tmp_path / "powercap"
    z = powercap / "intel-rapl:1"
    z.mkdir(parents=True)
    (z / "name").write_text("psys\n")
    (z / "energy_uj").write_text("0\n")
    (z / "max_energy_range_uj").write_text("262143328850\n")
    tel = Telemetry()
    tel.set(energy={"available": True, "reason": "", "idle_w": 3.0})
    view = SceneView()
    app = create_app(tel, None, lambda: None, lambda: None, interval=0.2, scene=view)
    server = StatusServer(app, "127.0.0.1", 0)
    server.start()
    stop = threading.Event()
    feeder = threading.Thread(target=_feed_like_a_run, args=(tel, stop, powercap), daemon=True)
    feeder.start()
    driver = _chromium()
    try:
        driver.get(f"http://127.0.0.1:{server.port}/")
        assert driver.title == "edge-runtime"
        # the camera panel says why it is empty, then shows the frame with the hazard drawn on it
        t0 = time.time()
        while "no camera frame" not in driver.execute_script(CAMERA)[2] and time.time() - t0 < 10:
            time.sleep(0.2)
        assert "no camera frame" in driver.execute_script(CAMERA)[2]
        frame = RGBDFrame(
            np.full((240, 320, 3), 90, np.uint8),
            np.ones((240, 320), np.float32),
            1.0,
            Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240),
            Extrinsics(np.eye(3), np.zeros(3)),
        )
        view.bind(lambda: frame, None)
        view.offer(
            5, np.zeros(6), [HazardEstimate(Ellipsoid.sphere([0.0, 0.0, 0.6], 0.05), np.zeros(3), 0.01)]
        )
        t0 = time.time()
        while driver.execute_script(CAMERA)[1] < 50 and time.time() - t0 < 10:
            time.sleep(0.2)
        width, magenta, status = driver.execute_script(CAMERA)
        assert width == 320 and magenta > 50, (width, magenta, status)
        assert "step 5" in status and "1 hazard" in status
        t0 = time.time()
        while time.time() - t0 < 30:
            drawn = {
                k: driver.execute_script(INKED, k)
                for k in ("latency", "loop", "h", "activity", "hazard", "power")
            }
            if all(points > 2 and inked > 50 for points, inked, *_ in drawn.values()):
                break
            time.sleep(0.5)
        for name, (points, inked, labels, axes, legend) in drawn.items():
            assert points > 2 and inked > 50, f"chart {name} drew no data ({points} points, {inked} px)"
            # no cursor on the chart: the legend shows the latest time and values, not dashes
            shown = [v for v in legend if v not in ("", "–", "--")]
            assert legend and legend[0] in shown and len(shown) > 1, f"chart {name}'s legend shows {legend}"
            assert axes[0] == "time since start (s)" and axes[1], f"chart {name} lacks axis labels"
            assert all(labels[1:]), f"chart {name} has a series without a legend label"
        assert drawn["h"][2][1:] == ["gripper", "wrist", "forearm_a", "forearm_b", "forearm_c", "margin"]
        assert "barrier deadline" in drawn["latency"][2]
        assert "condition moving" in driver.find_element("id", "episode").text
        assert "barrier" in driver.find_element("id", "energy-table").text
        driver.save_screenshot(str(tmp_path / "dashboard.png"))
        # without RAPL the energy card says why and splits the workloads' busy time instead
        tel.set(energy={"available": False, "reason": "no psys zone under /sys/class/powercap"})
        t0 = time.time()
        while "no RAPL" not in driver.find_element("id", "energy-table").text and time.time() - t0 < 10:
            time.sleep(0.2)
        table = driver.find_element("id", "energy-table").text
        assert "busy time (s) and share, no RAPL" in table and "barrier" in table and "%" in table, table
        assert "no psys zone" in driver.find_element("id", "energy-status").text
        # the end of a run: the summary shows and stays when the service goes away
        stop.set()
        feeder.join(timeout=5)
        tel.finish_episode(
            {
                "episode": 0,
                "scene": {"scene": 0, "type": "forearm"},
                "condition": "moving",
                "collision": False,
                "success": True,
                "contact": False,
                "time_to_success_s": 3.2,
                "steps": 64,
            }
        )
        tel.set(state="finished", summary={"episodes": [{"success": True, "collision": False}]})
        t0 = time.time()
        while not driver.find_element("id", "summary").is_displayed() and time.time() - t0 < 10:
            time.sleep(0.2)
        assert "Run finished" in driver.find_element("id", "summary").text
        assert "reached goal" in driver.find_element("id", "episodes").text
        server.stop()
        time.sleep(1.0)
        assert driver.find_element("id", "state").text == "finished"
    finally:
        driver.quit()
        stop.set()
        server.stop()


def test_only_a_well_formed_bearer_header_is_accepted(client):
    c, flags = client
    for header in (
        "s3cret",  # no scheme
        "Basic s3cret",
        "Bearer",
        "Bearer  s3cret",
        "Bearer s3cret ",
        "Bearer s3cretX",
        "Bearer s3cr\u00e9t",
    ):
        r = c.post("/control/stop", headers={"Authorization": header.encode("utf-8")})
        assert r.status_code == 401, header
    r = c.post("/control/stop", headers={"Authorization": b"Bearer \xff\xfe"})  # not UTF-8 either
    assert r.status_code == 401 and flags["stop"] == 0
    assert bearer_token("bearer s3cret") == b"s3cret"  # the scheme is case-insensitive (RFC 7235)


def test_api_docs_are_off_unless_asked_for():
    off = TestClient(create_app(Telemetry(), None, lambda: None, lambda: None))
    assert off.get("/docs").status_code == 404 and off.get("/openapi.json").status_code == 404
    on = TestClient(create_app(Telemetry(), None, lambda: None, lambda: None, docs=True))
    assert on.get("/docs").status_code == 200 and "/control/stop" in on.get("/openapi.json").json()["paths"]


def test_one_snapshot_serves_every_reader_in_its_window():
    now = [0.0]
    built = []
    shared = SharedSnapshot(lambda: str(len(built.append(1) or built)), 0.25, clock=lambda: now[0])
    texts = {shared.get() for _ in range(1000)}
    assert texts == {"1"} and shared.builds == 1
    now[0] = 0.3
    assert shared.get() == "2" and shared.builds == 2


def _raw_request(port: int, text: str) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(text.encode())
    return sock


def test_the_stop_wins_over_a_thousand_stream_clients():
    """1000 clients open /events at once; a stop is answered within 0.5 s and takes effect."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 2500:  # both ends of every connection live in this process
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(4096, hard), hard))
    halted = threading.Event()
    app = create_app(_telemetry(), "s3cret", halted.set, lambda: None, interval=0.5, max_streams=8)
    server = StatusServer(app, "127.0.0.1", 0)
    server.start()
    clients: list[socket.socket] = []
    try:
        for _ in range(1000):
            clients.append(_raw_request(server.port, "GET /events HTTP/1.1\r\nHost: x\r\n\r\n"))
        codes = []
        for sock in clients:
            sock.settimeout(30)
            try:
                codes.append(sock.recv(12)[9:12])
            except ConnectionResetError:  # closed to make room before its request was read
                codes.append(b"reset")
        # A starved server may close a few connections whose requests the kernel still held
        # (test below), never a stream: exactly 8 streams run and every other client is told.
        assert codes.count(b"200") == 8 and codes.count(b"503") + codes.count(b"reset") == 992
        assert codes.count(b"503") >= 900, codes.count(b"reset")
        t0 = time.monotonic()
        stop = _raw_request(
            server.port,
            "POST /control/stop HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer s3cret\r\n"
            "Content-Length: 0\r\nConnection: close\r\n\r\n",
        )
        answer = stop.recv(4096)
        answered_s = time.monotonic() - t0
        stop.close()
        assert answer.startswith(b"HTTP/1.1 200") and halted.is_set()
        assert answered_s < 0.5, f"the stop took {answered_s:.2f} s"
    finally:
        for sock in clients:
            sock.close()
        slots = app.state.stream_slots
        t_end = time.monotonic() + 10
        while slots.open and time.monotonic() < t_end:  # every closed stream gives its slot back
            time.sleep(0.05)
        server.stop()
    assert slots.open == 0


def _wait_until(condition, timeout_s: float = 20.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < t_end, "the server did not get there in time"
        time.sleep(0.01)


def test_room_is_made_from_answered_clients_first_then_half_heads_then_silent_ones():
    """Past the cap, an idle connection kept alive after its answer goes first, then one that
    sent part of a head, then one that sent nothing; a client that just arrived is kept."""
    app = create_app(_telemetry(), None, lambda: None, lambda: None)
    server = StatusServer(app, "127.0.0.1", 0, max_connections=8, head_timeout_s=60)
    server.start()
    held = server.server.server_state.connections
    socks: dict[str, socket.socket] = {}
    try:
        socks["silent"] = socket.create_connection(("127.0.0.1", server.port), timeout=10)
        _wait_until(lambda: len(held) == 1)
        for i in range(3):
            sock = _raw_request(server.port, "GET /status HTTP/1.1\r\nHost: x\r\n\r\n")
            sock.settimeout(10)
            assert sock.recv(12).startswith(b"HTTP/1.1 200")
            socks[f"answered{i}"] = sock
        for i in range(4):
            socks[f"half{i}"] = _raw_request(server.port, "GET /status HTTP/1.1\r\nHost:")
        _wait_until(lambda: len(held) == 8 and sum(c.room_rank == 1 for c in held) == 4)

        def closed(name: str) -> bool:  # reads what is left of its answer, then the end
            socks[name].settimeout(10)
            try:
                while socks[name].recv(65536):
                    pass
                return True
            except TimeoutError:
                return False

        order = ["answered0", "answered1", "answered2", "half0", "half1", "half2", "half3", "silent"]
        for n in range(1, len(order) + 1):
            socks[f"new{n}"] = socket.create_connection(("127.0.0.1", server.port), timeout=10)
            assert closed(order[n - 1]), f"connection {n} past the cap should close {order[n - 1]}"
            for kept in order[n:]:
                socks[kept].settimeout(0.05)
                try:
                    assert socks[kept].recv(1, socket.MSG_PEEK) != b"", f"{kept} closed too early"
                except TimeoutError:
                    pass
    finally:
        for sock in socks.values():
            sock.close()
        server.stop()


def test_no_request_the_schema_allows_gets_a_server_error():
    import schemathesis
    from hypothesis import HealthCheck, settings
    from schemathesis.checks import not_a_server_error

    app = create_app(_telemetry(), "s3cret", lambda: None, lambda: None, interval=0.01, docs=True)
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    tried = 0
    for result in schema.get_all_operations():
        operation = result.ok()
        if operation.path == "/events":
            continue  # an endless stream by default; its parameters are covered below
        strategy = operation.as_strategy()

        @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
        @given(case=strategy)
        def call(case):
            case.call_and_validate(checks=[not_a_server_error])

        call()
        tried += 1
    assert tried >= 5
    c = TestClient(app)
    for limit in ("-1", "x", "1e9", "99999999999999999999"):
        assert c.get(f"/events?limit={limit}").status_code == 422


def test_the_startup_phases_are_shown_until_the_first_step_and_timed():
    """Before the loop steps, /status and the status line say what the run is doing; the time
    of each phase until the first step is kept (on an injected clock)."""
    from edge_runtime.app.console import startup_line, status_line

    now = [100.0]
    tel = Telemetry(clock=lambda: now[0])
    tel.set(launch_s=3.0)
    for phase, spent in (
        ("loading the arm model", 2.0),
        ("making the scene", 5.0),
        ("fitting the hazard", 1.5),
    ):
        tel.enter_phase(phase)
        assert status_line(tel, 1, 4).startswith(f"[starting: {phase}] ep 1/4 step 0")
        now[0] += spent
    tel.enter_phase("running")
    tel.enter_phase("making the scene")  # the next episode's: no longer startup
    now[0] += 9.0
    s = tel.snapshot()
    assert s["phase"] == "making the scene"
    assert s["startup"]["first_step_s"] == pytest.approx(3.0 + 8.5)
    assert s["startup"]["phases_s"]["making the scene"] == pytest.approx(5.0)
    assert startup_line(s["startup"]).startswith(
        "startup: first step 11.5 s after the command started (making the scene 5.0 s, imports 3.0 s,"
    )
