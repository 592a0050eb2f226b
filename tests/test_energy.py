"""RAPL psys reader against a powercap tree laid out in a temporary directory."""

import os

import pytest

from edge_runtime.app.energy import EnergyMeter, EnergyUnavailable, find_zone, open_meter


def _zone(root, rel, name, energy, max_range=262143328850):
    z = root / rel
    z.mkdir(parents=True)
    (z / "name").write_text(name + "\n")
    (z / "energy_uj").write_text(f"{energy}\n")
    (z / "max_energy_range_uj").write_text(f"{max_range}\n")
    return z


def test_finds_psys_by_name_not_index(tmp_path):
    _zone(tmp_path, "intel-rapl:0", "package-0", 100)
    _zone(tmp_path, "intel-rapl:0/intel-rapl:0:0", "core", 50)
    z = _zone(tmp_path, "intel-rapl:1", "psys", 777)
    zone = find_zone("psys", tmp_path)
    assert zone.path == z and zone.read_uj() == 777


def test_absent_zone_lists_what_exists(tmp_path):
    _zone(tmp_path, "intel-rapl:0", "package-0", 100)
    with pytest.raises(EnergyUnavailable, match=r"no zone named 'psys'.*package-0"):
        find_zone("psys", tmp_path)
    meter, why = open_meter("rapl-psys", tmp_path / "nowhere")
    assert meter is None and "does not exist" in why


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_permission_error_is_a_reason(tmp_path):
    z = _zone(tmp_path, "intel-rapl:1", "psys", 5)
    (z / "energy_uj").chmod(0o000)
    with pytest.raises(EnergyUnavailable, match="no permission"):
        find_zone("psys", tmp_path)


def test_permission_error_is_a_reason_even_as_root(tmp_path, monkeypatch):
    z = _zone(tmp_path, "intel-rapl:1", "psys", 5)
    real = type(z).read_text

    def deny(self, *a, **k):
        if self.name == "energy_uj":
            raise PermissionError(13, "Permission denied", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(type(z), "read_text", deny)
    meter, why = open_meter("rapl-psys", tmp_path)
    assert meter is None and "no permission" in why and "energy_uj" in why


def test_wraparound_and_idle_floor(tmp_path):
    z = _zone(tmp_path, "intel-rapl:1", "psys", 0, max_range=1_000_000)
    clock = iter([0.0, 1.0, 1.0, 3.0]).__next__
    meter = EnergyMeter(find_zone("psys", tmp_path), clock=clock)
    (z / "energy_uj").write_text("900000")
    a = meter.sample()
    (z / "energy_uj").write_text("0")  # the counter wrapped: 1_000_001 - 900_000 uj later
    idle = meter.between(a, meter.sample())
    assert idle.joules == pytest.approx(0.100001) and idle.watts == pytest.approx(0.100001)
    meter.idle_w = idle.watts
    counter = {"uj": 0}

    def work():
        counter["uj"] += 200_000  # 4 calls spend 0.8 J in the 2 s the clock gives them
        (z / "energy_uj").write_text(str(counter["uj"]))

    r = meter.per_invocation(work, repeats=4)
    assert r["energy_j"] == pytest.approx((0.8 - 0.100001 * 2) / 4, rel=1e-9)
    assert r["power_w"] == pytest.approx((0.8 - 0.100001 * 2) / 2, rel=1e-9)
    with pytest.raises(RuntimeError, match="measure_idle"):
        EnergyMeter(meter.zone).per_invocation(work, 1)


def test_energy_disabled_and_unknown_source(tmp_path):
    assert open_meter("none")[1].startswith("energy disabled")
    assert "unknown energy source" in open_meter("smart-plug")[1]


def test_power_sampler_publishes_watts_and_splits_energy_by_busy_time(tmp_path):
    from edge_runtime.app.energy import PowerSampler
    from edge_runtime.server.app import create_app
    from edge_runtime.telemetry import Telemetry

    z = _zone(tmp_path, "intel-rapl:1", "psys", 0)
    t = {"now": 0.0}
    meter = EnergyMeter(find_zone("psys", tmp_path), clock=lambda: t["now"])
    meter.idle_w = 2.0
    tel = Telemetry(clock=lambda: t["now"])
    sampler = PowerSampler(meter, tel)
    # 1 s at 5 W: 3 J above the 2 W floor, barrier busy 30 ms and flow 10 ms of it -> 3:1
    tel.record_latency("barrier", 30.0)
    tel.record_latency("flow", 10.0)
    t["now"], uj = 1.0, 5_000_000
    (z / "energy_uj").write_text(str(uj))
    assert sampler.tick() == pytest.approx(5.0)
    assert sampler.workload_j == pytest.approx({"barrier": 2.25, "flow": 0.75})
    # then 2 s at 2 W (idle): no energy above the floor, nothing more attributed
    tel.record_latency("barrier", 5.0)
    t["now"], uj = 3.0, uj + 4_000_000
    (z / "energy_uj").write_text(str(uj))
    assert sampler.tick() == pytest.approx(2.0)
    assert sampler.workload_j["barrier"] == pytest.approx(2.25)
    snap = tel.snapshot()
    assert snap["energy"]["workload_j"] == pytest.approx({"barrier": 2.25, "flow": 0.75})
    history = dict(zip(snap["history"]["columns"], snap["history"]["rows"][-1], strict=True))
    assert history["power_w"] == pytest.approx(2.0)
    tel.set(energy={"available": True, "energy_j": 3.0, "idle_w": 2.0})
    text = create_app(tel, None, lambda: None, lambda: None).state.metrics_text.get()
    assert 'edge_runtime_workload_energy_joules_total{workload="barrier"} 2.25' in text
    assert "edge_runtime_power_watts 2.0" in text
