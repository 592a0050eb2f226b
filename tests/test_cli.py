"""Command-line entry points: exit codes and messages."""

import json
import re

import pytest

from edge_runtime.app.cli import main as edge_main
from edge_runtime.app.console import HelpFormatter
from edge_runtime.robots import load_guards
from profiling.profile import main as profile_main


@pytest.mark.slow
def test_guards_command_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "guards.yaml"
    assert edge_main(["guards", "so101", "--out", str(out)]) == 0  # --out alone writes (docs/shield.md)
    gs = load_guards(out)
    assert len(gs.select(["gripper", "wrist", "forearm_distal", "forearm_mid", "forearm_proximal"])) == 5
    printed = capsys.readouterr().out
    assert "forearm_mid" in printed and f"wrote {out}" in printed


def test_guards_command_errors(tmp_path, capsys):
    assert edge_main(["guards", "ur5"]) == 2
    assert edge_main(["guards", "so101", "--model", str(tmp_path / "none.xml")]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.slow
def test_profile_barrier_json(capsys, tmp_path):
    assert (
        profile_main(["--workload", "barrier", "-n", "30", "--paced", "5", "--json", "--out", str(tmp_path)])
        == 0
    )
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
    args = ["-n", "20", "--paced", "3", "--chunk-episodes", "1", "--planner-problems", "2", "--json"]
    assert profile_main([*args, "--out", str(tmp_path)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["workloads"]) == {"barrier", "flow", "policy", "chunk", "planner"}
    for w in doc["workloads"].values():
        assert w["p99_ms"] >= w["p50_ms"] > 0
        assert w["energy"]["available"] is False and w["energy"]["reason"]
    chunk = doc["workloads"]["chunk"]
    assert chunk["episodes"] == 1 and chunk["chunks"] > 0 and chunk["numpy_reference"]["n"] == 20
    assert chunk["pi05_sized"]["waypoints"] == 50 and "meets_target" in chunk
    planner = doc["workloads"]["planner"]
    assert planner["n"] == 2 and 0 <= planner["found"] <= 2 and planner["checks_p50"] > 0
    assert (tmp_path / "barrier_flow_policy_chunk_planner_cpu.png").stat().st_size > 1000
    md = (tmp_path / "barrier_flow_policy_chunk_planner_cpu.md").read_text()
    assert "| policy |" in md and "Chunk pass on" in md and "--chunk-episodes 1" in md
    assert "Planner: " in md and "--planner-problems 2" in md


@pytest.mark.slow
def test_profile_precision_table_crosses_weights_and_precision(capsys):
    pytest.importorskip(
        "torch", reason="the table exports a random-weight pi0.5 with torch (the [export] extra)"
    )
    args = ["--workload", "policy", "--policy-arch", "tiny", "--weights", "f32,int8", "--precision", "f32"]
    args += ["--no-files"]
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


def test_profile_writes_to_a_folder_per_host_and_date_by_default(tmp_path, monkeypatch, capsys):
    from profiling.profile import default_out_dir

    monkeypatch.chdir(tmp_path)
    assert profile_main(["--workload", "policy", "-n", "5"]) == 0
    folder = tmp_path / default_out_dir()
    assert folder.parent == tmp_path / "profiling" / "results"
    assert sorted(p.name for p in folder.iterdir()) == ["policy_cpu.json", "policy_cpu.md", "policy_cpu.png"]
    assert str(default_out_dir()) in capsys.readouterr().err
    assert profile_main(["--workload", "policy", "-n", "5", "--no-files"]) == 0
    assert len(list(folder.iterdir())) == 3  # nothing new


def test_every_flag_of_every_command_says_what_it_does():
    """Every option of every command has help text, and every command shows its defaults."""
    import argparse

    from edge_runtime.app.cli import build_parser as cli_parser
    from edge_runtime.app.runner import build_parser as run_parser
    from profiling.evaluate import build_parser as evaluate_parser
    from profiling.profile import build_parser as profile_parser

    sub = next(a for a in cli_parser()._actions if isinstance(a, argparse._SubParsersAction))
    parsers = {"run": run_parser(), "evaluate": evaluate_parser(), "profile": profile_parser()}
    parsers.update({name: sub.choices[name] for name in ("export", "guards", "calibrate")})
    for name, parser in parsers.items():
        assert parser.formatter_class is HelpFormatter, name
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
                continue
            assert action.help and len(action.help) > 3, f"{name} {action.option_strings or action.dest}"
        text = " ".join(parser.format_help().split())  # as read, not as wrapped
        # a default said once, never "(default: None)"; no module or class names of ours
        assert "(default: None)" not in text and "(default: False)" not in text, name
        assert not re.search(r"\(default[^)]*\)\s*\(default", text), name
        assert not re.search(r"\b[a-z_]+\.[A-Z][A-Za-z]+(Driver|Episode|Config)\b", text), name
    assert "--seed SEED scene seed (the scenes of `evaluate --seed`) (default: 0)" in " ".join(
        parsers["run"].format_help().split()
    )  # a zero is a value


@pytest.mark.parametrize(
    "hidden, argv, extra",
    [
        ("torch", ["export", "detector", "--random-config", "tiny", "--out", "OUT"], "[export]"),
        (
            "openvino",
            ["profile", "--workload", "policy", "--policy-config", "deployed", "--no-files"],
            "[openvino]",
        ),
    ],
)
def test_a_missing_extra_is_one_line_naming_it(tmp_path, hidden, argv, extra):
    """Without the optional module: exit 2 and one line naming the extra, no traceback."""
    import subprocess
    import sys

    argv = [a.replace("OUT", str(tmp_path / "out")) for a in argv]
    code = (
        f"import sys; sys.modules[{hidden!r}] = None\n"
        f"from edge_runtime.app.cli import main\nsys.exit(main({argv!r}))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and hidden in lines[0] and extra in lines[0], done.stderr
    assert "Traceback" not in done.stderr


def test_the_status_line_fits_the_terminal_and_never_says_nan():
    from edge_runtime.app.console import status_line
    from edge_runtime.telemetry import Telemetry

    tel = Telemetry()
    tel.set(state="running")
    first = status_line(tel, 1, 4)
    assert "nan" not in first and len(first) <= 80 and "barrier -" in first
    tel.enter_phase("running")  # the loop steps
    for _ in range(50):
        tel.record_latency("barrier", 0.123)
        tel.record_latency("step", 2.0)
        tel.step(0.05, 0.123, 0.0571, (0.1, 0.2, 0.3), True, 0.01)
    full = status_line(tel, 3, 4, width=200)
    assert "barrier 0.123/0.123 ms" in full and "min h 57.1 mm" in full and "jitter" in full
    for width in (40, 60, 80, 100):
        line = status_line(tel, 3, 4, width)
        assert len(line) <= width and "nan" not in line and line.startswith("[running] ep 3/4")
    assert "jitter" not in status_line(tel, 3, 4, width=80)  # the least important field goes first


def test_a_run_that_stops_short_says_so_in_its_summary():
    from edge_runtime.app.console import episodes_field

    assert episodes_field(4, {"asked": 4, "why": None}) == "episodes 4 of 4"
    short = episodes_field(3, {"asked": 4, "why": "CameraStopped: no frame within 60.0 s"})
    assert short == "episodes 3 of 4 (ended early: CameraStopped: no frame within 60.0 s)"
    assert "ended early: unknown" in episodes_field(3, {"asked": 4, "why": None})  # never silently short
    # the last episode cut by Ctrl-C is counted, and the run still says it ended early
    assert "ended early: interrupted" in episodes_field(4, {"asked": 4, "why": "interrupted (Ctrl-C)"})


def test_compile_builds_every_kernel_and_times_each(capsys):
    """`edge-runtime compile` (after install) leaves the shield's kernels in numba's cache; its
    lines name each kernel with the seconds it took."""
    from numba.core.dispatcher import Dispatcher

    from edge_runtime.shield import chunk_kernel, step_kernel

    assert edge_main(["compile"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"shield step\s+\d+\.\d s", out) and re.search(r"chunk pass\s+\d+\.\d s", out)
    for module in (step_kernel, chunk_kernel):
        kernels = [f for f in vars(module).values() if isinstance(f, Dispatcher)]
        assert kernels and any(k.signatures for k in kernels), module.__name__  # compiled, not lazy


def test_a_stage_bar_counts_its_stages_on_stderr_and_is_silent_when_off(capsys):
    from edge_runtime.app.progress import Stages

    quiet = Stages(2, "export x", on=False)
    quiet.done("a")
    quiet.close()
    assert capsys.readouterr().err == ""
    ticks = Stages(2, "export x")
    ticks.done("first: converted")
    ticks.done("second: saved")
    ticks.close()
    err = capsys.readouterr().err
    assert "export x: 100%" in err and "2/2" in err and "second: saved" in err
