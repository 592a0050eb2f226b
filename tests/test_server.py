"""The status service: schema, Prometheus text, SSE, tokens, and the dashboard in Chromium."""

import json
import shutil
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from edge_runtime.server.app import StatusServer, create_app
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
