"""Command-line entry points: exit codes and messages."""

import json

import pytest

from edge_runtime.cli import main as edge_main
from edge_runtime.shield import GuardSet
from profiling.profile import main as profile_main


@pytest.mark.slow
def test_guards_command_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "guards.yaml"
    assert edge_main(["guards", "so101", "--write", "--out", str(out)]) == 0
    gs = GuardSet.load(out)
    assert len(gs.select(["gripper", "wrist", "forearm_distal", "forearm_mid", "forearm_proximal"])) == 5
    assert "forearm_mid" in capsys.readouterr().out


def test_guards_command_errors(tmp_path, capsys):
    assert edge_main(["guards", "ur5"]) == 2
    assert edge_main(["guards", "so101", "--model", str(tmp_path / "none.xml")]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.slow
def test_profile_barrier_json(capsys):
    assert profile_main(["--workload", "barrier", "-n", "30", "--paced", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("p50_ms", "p99_ms", "n", "speedup_p99", "max_abs_diff"):
        assert key in result
    assert result["n"] == 30 and result["max_abs_diff"] < 1e-9  # the compiled step against CVXPY
    assert set(result["reference"]) >= {"name", "p50_ms", "p99_ms"}
    assert result["variants"]["numpy-step"]["max_abs_diff"] < 1e-9
    paced = result["paced"]
    assert paced["n"] == 5 and paced["pace_ms"] == 50 and paced["p99_ms"] >= paced["p50_ms"] > 0


def test_profile_missing_device_exits_2(capsys):
    assert profile_main(["--device", "npu", "--workload", "barrier"]) == 2
    err = capsys.readouterr().err
    assert "NPU" in err and "available" in err
    assert profile_main(["--device", "npu"]) == 2
    assert profile_main(["--workload", "teleport"]) == 2
    assert profile_main(["--workload", "detector"]) == 2
    assert "is not profiled here" in capsys.readouterr().err


@pytest.mark.slow
def test_profile_all_on_cpu_writes_json_markdown_and_plot(tmp_path, capsys):
    assert profile_main(["-n", "20", "--paced", "3", "--json", "--out", str(tmp_path)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["workloads"]) == {"barrier", "flow", "policy"}
    for w in doc["workloads"].values():
        assert w["p99_ms"] >= w["p50_ms"] > 0
        assert w["energy"]["available"] is False and w["energy"]["reason"]
    assert (tmp_path / "barrier_flow_policy_cpu.png").stat().st_size > 1000
    assert "| policy |" in (tmp_path / "barrier_flow_policy_cpu.md").read_text()


@pytest.mark.slow
def test_profile_precision_table_crosses_weights_and_precision(capsys):
    args = ["--workload", "policy", "--policy-arch", "tiny", "--weights", "f32,int8", "--precision", "f32"]
    assert profile_main([*args, "--policy-calls", "2", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)["precision_table"]
    rows = {(r["weights"], r["precision"]): r for r in table["rows"]}
    assert set(rows) == {("f32", "f32"), ("int8", "f32")} and table["config"] == "deployed"
    assert rows[("f32", "f32")]["rel_err_vs_f32"] == 0.0  # the reference itself
    assert 0 < rows[("int8", "f32")]["rel_err_vs_f32"] < 0.05
    assert rows[("int8", "f32")]["weights_mib"] < rows[("f32", "f32")]["weights_mib"]
    assert all(r["runs_at"] == "f32" and r["p99_ms"] >= r["p50_ms"] > 0 for r in rows.values())


def test_profile_rejects_unknown_weights_and_precisions(capsys):
    assert profile_main(["--workload", "policy", "--weights", "f8"]) == 2
    assert profile_main(["--workload", "policy", "--precision", "f64"]) == 2
    err = capsys.readouterr().err
    assert "f8" in err and "f64" in err
