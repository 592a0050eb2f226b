"""The Grafana dashboard in the repo queries only series that /metrics serves."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from edge_runtime.app.energy import EnergyMeter, PowerSampler, find_zone
from edge_runtime.server.app import create_app
from edge_runtime.telemetry import Telemetry

GRAFANA = Path(__file__).resolve().parents[1] / "edge_runtime" / "server" / "grafana"


def _a_run(tmp_path) -> Telemetry:
    """Telemetry as a simulated run leaves it: guards, truth, flow, policy, events, RAPL power."""
    zone = tmp_path / "intel-rapl:1"
    zone.mkdir()
    (zone / "name").write_text("psys\n")
    (zone / "energy_uj").write_text("0\n")
    (zone / "max_energy_range_uj").write_text("262143328850\n")
    t = {"now": 0.0}
    tel = Telemetry(clock=lambda: t["now"])
    meter = EnergyMeter(find_zone("psys", tmp_path), clock=lambda: t["now"])
    meter.idle_w = 3.0
    sampler = PowerSampler(meter, tel)
    tel.set(
        h_rows=("gripper", "wrist", "forearm"),
        shield_margin_m=0.01,
        energy={"available": True, "energy_j": 1.0},
    )
    tel.start_episode({"index": 0, "condition": "moving"})
    for i in range(40):
        t["now"] = 0.05 * i
        tel.record_latency("barrier", 0.2)
        tel.record_latency("flow", 1.5)
        tel.record_latency("policy", 45.0)
        tel.count("holds", int(i % 10 == 0))
        tel.count("recoveries", int(i == 20))
        tel.count("chunks_late", int(i == 21))
        tel.event("recovery" if i == 20 else "chunk_late", "barrier", "x")
        tel.step(
            0.2, 0.2, 0.03, np.array([0.2, 0.0, 0.05]), i % 2 == 0, 0.004, 50.1, np.array([0.03, 0.04, 0.05])
        )
        tel.mark_truth(np.array([0.201, 0.0, 0.05]))
    (zone / "energy_uj").write_text("10000000\n")
    sampler.tick()
    return tel


def _queried_series(dashboard: dict) -> dict[str, set[str]]:
    """Metric name -> the labels its panels use in legends (every expr of every panel)."""
    out: dict[str, set[str]] = {}
    for panel in dashboard["panels"]:
        for target in panel["targets"]:
            labels = set(re.findall(r"\{\{(\w+)\}\}", target.get("legendFormat", "")))
            for group in re.findall(r"by \(([\w, ]+)\)", target["expr"]):
                labels |= {label.strip() for label in group.split(",")}
            for name in re.findall(r"\b(edge_runtime_\w+)", target["expr"]):
                out.setdefault(name, set()).update(labels - {"le", "instance"})
    return out


def test_every_series_the_dashboard_queries_is_served(tmp_path):
    dashboard = json.loads((GRAFANA / "edge-runtime.json").read_text())
    text = TestClient(create_app(_a_run(tmp_path), None, lambda: None, lambda: None)).get("/metrics").text
    served: dict[str, set[str]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            served.setdefault(sample.name, set()).update(sample.labels)
    queried = _queried_series(dashboard)
    assert len(queried) >= 15
    missing = sorted(set(queried) - set(served))
    assert not missing, f"the dashboard queries series /metrics does not serve: {missing}"
    for name, labels in queried.items():
        assert labels <= served[name], f"{name}: the dashboard uses labels {labels - served[name]} it lacks"


def test_every_panel_has_a_title_a_unit_and_the_chosen_datasource():
    dashboard = json.loads((GRAFANA / "edge-runtime.json").read_text())
    variables = {v["name"] for v in dashboard["templating"]["list"]}
    assert {"datasource", "instance"} <= variables
    ids = [p["id"] for p in dashboard["panels"]]
    assert len(ids) == len(set(ids))
    for panel in dashboard["panels"]:
        assert panel["title"] and panel["fieldConfig"]["defaults"]["unit"], panel["title"]
        assert panel["datasource"]["uid"] == "${datasource}"
        for target in panel["targets"]:
            assert 'instance=~"$instance"' in target["expr"], (panel["title"], target["expr"])


def test_the_scrape_config_points_at_metrics():
    config = yaml.safe_load((GRAFANA / "prometheus.yml").read_text())
    (job,) = config["scrape_configs"]
    assert job["metrics_path"] == "/metrics" and job["static_configs"][0]["targets"]


@pytest.mark.parametrize("missing", ["edge_runtime_power_watts", "edge_runtime_barrier_h_meters"])
def test_a_series_that_is_not_served_is_caught(tmp_path, missing):
    """The check above can fail: a dashboard asking for a renamed series is reported."""
    dashboard = json.loads((GRAFANA / "edge-runtime.json").read_text())
    text = TestClient(create_app(_a_run(tmp_path), None, lambda: None, lambda: None)).get("/metrics").text
    served = {s.name for f in text_string_to_metric_families(text) for s in f.samples}
    renamed = json.loads(json.dumps(dashboard).replace(missing, missing + "_renamed"))
    assert set(_queried_series(renamed)) - served == {missing + "_renamed"}
