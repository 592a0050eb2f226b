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

from edge_runtime.server.app import SharedSnapshot, StatusServer, bearer_token, create_app
from edge_runtime.telemetry import Telemetry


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


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromedriver") is None, reason="Debian chromium-driver not installed")
def test_dashboard_updates_in_headless_chromium():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    tel = _telemetry()
    server = StatusServer(create_app(tel, None, lambda: None, lambda: None, interval=0.2), "127.0.0.1", 0)
    server.start()
    stop = threading.Event()

    def feed():
        i = 0
        while not stop.is_set():
            i += 1
            tel.record_latency("barrier", 0.1 + 0.05 * (i % 10))
            tel.step(
                0.2, 0.1 + 0.05 * (i % 10), 0.02 * (i % 5), np.array([0.2 + 0.01 * i, 0.0, 0.05]), i % 2 == 0
            )
            time.sleep(0.05)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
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
    ):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    try:
        driver.get(f"http://127.0.0.1:{server.port}/")
        assert driver.title == "edge-runtime"

        def updates():
            return int(driver.find_element("id", "updates").text)

        def chart():
            return driver.execute_script("return document.getElementById('latency-chart').toDataURL()")

        t0 = time.time()
        while updates() < 2 and time.time() - t0 < 15:
            time.sleep(0.2)
        first_count, first_chart = updates(), chart()
        assert first_count >= 2, "the page must receive the event stream"
        time.sleep(1.5)
        assert updates() > first_count
        assert chart() != first_chart, "the latency figure must change as telemetry arrives"
        assert driver.find_element("id", "barrier-p50").text != "–"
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
        for sock in clients:  # every client has its answer: 1000 connections are open
            sock.settimeout(30)
            codes.append(sock.recv(12)[9:12])
        assert codes.count(b"200") == 8 and codes.count(b"503") == 992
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
