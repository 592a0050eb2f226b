"""RAPL psys reader against a powercap tree laid out in a temporary directory."""

import os

import pytest

from edge_runtime.energy import EnergyMeter, EnergyUnavailable, find_zone, open_meter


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
