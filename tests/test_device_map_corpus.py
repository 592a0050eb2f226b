"""A corpus of malformed device maps: each one is refused by `edge-runtime run` with exit 2 and one
line on stderr naming the file (and, where there is one, the key). Nothing is silently accepted."""

from __future__ import annotations

import re

import pytest

from edge_runtime.app.cli import main as cli_main
from edge_runtime.device_map import DEVICE_MAPS_DIR

SIM = (DEVICE_MAPS_DIR / "sim.yaml").read_text()
BOMB = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{c}: &{c} [{', '.join([f'*{p}'] * 10)}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True)
)


def _shield_as(value: str) -> str:
    """sim.yaml with its whole shield section replaced by one scalar or list."""
    return re.sub(r"^shield:\n(?:  .*\n)+", f"shield: {value}\n", SIM, count=1, flags=re.M)


def edit(old: str, new: str) -> str:
    assert old in SIM, old
    return SIM.replace(old, new, 1)


CORPUS: dict[str, tuple[bytes | str, str]] = {
    # -- the file itself
    "empty": ("", "expected a mapping at the top level"),
    "null": ("~\n", "expected a mapping at the top level"),
    "a list": ("- control\n- arm\n", "expected a mapping at the top level"),
    "a scalar": ("20\n", "expected a mapping at the top level"),
    "not UTF-8": (SIM.encode() + b"\n# caf\xe9\n", "not UTF-8: byte 0xe9 at offset"),
    "UTF-16": (SIM.encode("utf-16"), "not UTF-8"),
    "binary": (bytes(range(256)) * 4, "not UTF-8"),
    "NUL bytes": ("control: {rate_hz: 20}\x00\n", "not valid YAML"),
    "bad YAML": ("workloads: [\n", "not valid YAML"),
    "tabs": ("control:\n\trate_hz: 20\n", "not valid YAML"),
    "over 1 MiB": ("# " + "x" * (1 << 20) + "\n", "larger than"),
    "10,000 deep": ("a: " + "[" * 10_000 + "]" * 10_000 + "\n", "nested deeper than"),
    "anchor bomb": (BOMB, "more than 100000 elements"),
    "mixed-type keys": ("1: 2\ncontrol: {rate_hz: 20}\n", "key 1 is not a string"),
    "a list as a key": (edit("workloads:", "? [a, b]\n: 1\nworkloads:"), "unhashable key"),
    "nested int key": (edit("  barrier:  {device: CPU, cadence: step}", "  7: {device: CPU}"), "key 7"),
    "duplicate top key": (SIM + "control: {rate_hz: 30}\n", "key 'control' given twice"),
    "duplicate nested key": (edit("rate_hz: 20", "rate_hz: 20\n  rate_hz: 30"), "key 'rate_hz' given twice"),
    "unknown top key": (SIM + "robots: 2\n", "robots: 2: unknown key"),
    # -- control and the arm
    "rate_hz: true": (edit("rate_hz: 20", "rate_hz: true"), "control.rate_hz: True"),
    "rate_hz: ten": (edit("rate_hz: 20", "rate_hz: ten"), "control.rate_hz: 'ten'"),
    "rate_hz: .nan": (edit("rate_hz: 20", "rate_hz: .nan"), "control.rate_hz"),
    "rate_hz: 5000": (edit("rate_hz: 20", "rate_hz: 5000"), "control.rate_hz: 5000"),
    "control a list": (edit("control:\n  rate_hz: 20", "control: [20]"), "control: [20]: expected a mapping"),
    "arm backend": (edit("backend: sim\ncamera", "backend: ur5\ncamera"), "arm.backend: 'ur5'"),
    "arm port: true": (edit("backend: sim\ncamera", "backend: sim\n  port: true\ncamera"), "arm.port: True"),
    "arm hold_s: -1": (edit("backend: sim\ncamera", "backend: sim\n  hold_s: -1\ncamera"), "arm.hold_s: -1"),
    "calibration dir missing": (
        edit("backend: sim\ncamera", "backend: sim\n  calibration_dir: /nowhere/cal\ncamera"),
        "arm.calibration_dir",
    ),
    "camera fps: 1e9": (
        edit("backend: sim\nenergy", "backend: sim\n  fps: 1000000000\nenergy"),
        "camera.fps",
    ),
    "camera wrist: true": (
        edit("backend: sim\nenergy", "backend: sim\n  wrist: true\nenergy"),
        "camera.wrist",
    ),
    "energy: 5": (edit("energy: rapl-psys", "energy: 5"), "energy: 5"),
    # -- workloads
    "no workloads": (SIM.split("workloads:")[0] + "shield: {}\n", "workloads: None"),
    "workloads a list": (edit("workloads:", "workloads: [policy]\nx_workloads:"), "workloads"),
    "no policy": (
        edit("  policy:   {device: CPU, cadence: chunk, options: {kind: scripted, chunk: 10}}\n", ""),
        "at least policy and barrier",
    ),
    "no barrier": (edit("  barrier:  {device: CPU, cadence: step}\n", ""), "at least policy and barrier"),
    "unknown workload": (edit("  namer:", "  teleporter:"), "workloads.teleporter"),
    "device: TPU": (
        edit("device: CPU, cadence: step", "device: TPU, cadence: step"),
        "workloads.barrier.device",
    ),
    "device: 5": (
        edit("device: CPU, cadence: step", "device: 5, cadence: step"),
        "workloads.barrier.device: 5",
    ),
    "no cadence": (edit("{device: CPU, cadence: step}", "{device: CPU}"), "workloads.barrier.cadence"),
    "barrier per chunk": (
        edit("device: CPU, cadence: step", "device: CPU, cadence: chunk"),
        "the barrier runs at step",
    ),
    "detector per step": (
        edit("detector: {device: CPU, cadence: reset", "detector: {device: CPU, cadence: step"),
        "the detector runs at reset",
    ),
    "policy at reset": (edit("cadence: chunk", "cadence: reset"), "the policy runs at chunk"),
    "stride 0": (edit("cadence: stride 5", "cadence: stride 0"), "workloads.flow.cadence"),
    "stride 1e9": (edit("cadence: stride 5", "cadence: stride 1000000000"), "workloads.flow.cadence"),
    "cadence: sometimes": (edit("cadence: stride 5", "cadence: sometimes"), "workloads.flow.cadence"),
    "cadence: 5": (edit("cadence: stride 5", "cadence: 5"), "workloads.flow.cadence: 5"),
    "fallback a string": (
        edit("{device: CPU, cadence: step}", "{device: CPU, cadence: step, fallback: GPU}"),
        "workloads.barrier.fallback",
    ),
    "fallback: [TPU]": (
        edit("{device: CPU, cadence: step}", "{device: CPU, cadence: step, fallback: [TPU]}"),
        "workloads.barrier.fallback.0",
    ),
    "chunk: 0": (edit("chunk: 10", "chunk: 0"), "workloads.policy.options.chunk: 0"),
    "chunk: ten": (edit("chunk: 10", 'chunk: "ten"'), "workloads.policy.options.chunk: 'ten'"),
    "chunk: 2.5": (edit("chunk: 10", "chunk: 2.5"), "workloads.policy.options.chunk: 2.5"),
    "policy kind": (edit("kind: scripted", "kind: magic"), "workloads.policy.options.kind"),
    "policy option typo": (edit("chunk: 10", "chnk: 10"), "workloads.policy.options.chnk: 10: unknown key"),
    "barrier options": (
        edit("{device: CPU, cadence: step}", "{device: CPU, cadence: step, options: {x: 1}}"),
        "workloads.barrier.options.x",
    ),
    "options a list": (
        edit("options: {kind: scripted, chunk: 10}", "options: [1]"),
        "workloads.policy.options",
    ),
    "detector model_dir missing": (
        edit("options: {max_hazards: 2}", "options: {max_hazards: 2, model_dir: nowhere/gdino}"),
        "workloads.detector.options.model_dir",
    ),
    "detector max_hazards 0": (
        edit("options: {max_hazards: 2}", "options: {max_hazards: 0}"),
        "workloads.detector.options.max_hazards",
    ),
    "detector max_hazards as text": (
        edit("options: {max_hazards: 2}", "options: {max_hazards: two}"),
        "workloads.detector.options.max_hazards",
    ),
    "detector offline latency negative": (
        edit("options: {max_hazards: 2}", "options: {max_hazards: 2, offline_latency_ms: -5}"),
        "workloads.detector.options.offline_latency_ms",
    ),
    "detector offline latency infinite": (
        edit("options: {max_hazards: 2}", "options: {max_hazards: 2, offline_latency_ms: .inf}"),
        "workloads.detector.options.offline_latency_ms",
    ),
    "pi05 export missing": (
        edit("kind: scripted, chunk: 10", "kind: pi05, export: nowhere/pi05, task: pick"),
        "no such export directory",
    ),
    # -- shield, recovery, uncertainty
    "alpha: 1e300": (edit("shield:\n", "shield:\n  alpha: 1.0e+300\n"), "shield.alpha: 1e+300"),
    "alpha: 50 at 20 Hz": (edit("shield:\n", "shield:\n  alpha: 50\n"), "at most 1"),
    "alpha: true": (edit("shield:\n", "shield:\n  alpha: true\n"), "shield.alpha: True"),
    "command_limit: .inf": (edit("command_limit: 3.0", "command_limit: .inf"), "shield.command_limit: inf"),
    "command_limit: -1": (edit("command_limit: 3.0", "command_limit: -1"), "shield.command_limit: -1"),
    "shield.dt": (edit("shield:\n", "shield:\n  dt: 0.1\n"), "shield.dt: 0.1"),
    "solver": (edit("shield:\n", "shield:\n  solver: gurobi\n"), "shield.solver: 'gurobi'"),
    "unknown shield key": (edit("command_limit: 3.0", "command_limt: 3.0"), "unknown key"),
    "unknown guard": (edit("guards: [gripper,", "guards: [claw, gripper,"), "unknown guard"),
    "no guards": (
        edit(
            "guards: [gripper, wrist, forearm_distal, forearm_mid, forearm_proximal, upper_arm]", "guards: []"
        ),
        "at least one guard",
    ),
    "guards a string": (edit("guards: [gripper,", "guards: 7\n  x: [gripper,"), "shield"),
    "hazard_velocity: yes please": (
        edit("hazard_velocity: true", "hazard_velocity: yes please"),
        "shield.hazard_velocity",
    ),
    "uncertainty a list": (
        edit("uncertainty: {}", "uncertainty: [1]"),
        "uncertainty: [1]: expected a mapping",
    ),
    "max_radius: 5": (edit("uncertainty: {}", "uncertainty: {max_radius: 5}"), "uncertainty.max_radius: 5"),
    "recovery stall_steps: 1.5": (
        edit("recovery: {}", "recovery: {stall_steps: 1.5}"),
        "recovery.stall_steps",
    ),
    "recovery speed: .nan": (edit("recovery: {}", "recovery: {speed: .nan}"), "recovery.speed"),
    "recovery tuck: [a]": (edit("recovery: {}", "recovery: {tuck: [a]}"), "recovery.tuck"),
    "shield: false": (_shield_as("false"), "shield: False: expected a mapping"),
    "shield: 0": (_shield_as("0"), "shield: 0: expected a mapping"),
    "shield: []": (_shield_as("[]"), "shield: []: expected a mapping"),
    "guards repeated": (
        edit("guards: [gripper, wrist,", "guards: [gripper, gripper, wrist,"),
        "names gripper more than once",
    ),
    "stride in Arabic-Indic digits": (edit("cadence: stride 5", 'cadence: "stride \u0665"'), "cadence"),
    "planner max_checks: many": (edit("planner: {}", "planner: {max_checks: many}"), "planner.max_checks"),
    "uncertainty max_speed: -1": (
        edit("uncertainty: {}", "uncertainty: {max_speed: -1}"),
        "uncertainty.max_speed: -1",
    ),
    "uncertainty innovation_window: 2.5": (
        edit("uncertainty: {}", "uncertainty: {innovation_window: 2.5}"),
        "uncertainty.innovation_window",
    ),
    "guards: !!set": (
        edit("guards: [gripper,", "guards: !!set {gripper: null}\n  x: [gripper,"),
        "a set at shield.guards",
    ),
    "40,000 guards": (
        edit(
            "guards: [gripper, wrist, forearm_distal, forearm_mid, forearm_proximal, upper_arm]",
            "guards: [" + ", ".join(["gripper"] * 40_000) + "]",
        ),
        "shield.guards",
    ),
    "an unquoted date": (
        edit("command_limit: 3.0", "command_limit: 2026-12-18"),
        "a date at shield.command_limit",
    ),
    "token_env: !!binary": (
        edit("token_env: EDGE_RUNTIME_TOKEN", "token_env: !!binary aGk="),
        "a bytes at server.token_env",
    ),
    "merge key twice with an override": (
        edit(
            "  barrier:  {device: CPU, cadence: step}",
            "  barrier:  {<<: {device: CPU}, cadence: step, cadence: step}",
        ),
        "key 'cadence' given twice",
    ),
    "detector model_dir: /": (
        edit("options: {max_hazards: 2}", "options: {max_hazards: 2, model_dir: /}"),
        "not a detector export: no manifest.json, detector.xml",
    ),
    "pi05 export: a folder without one": (
        edit("kind: scripted, chunk: 10", "kind: pi05, export: /usr, task: pick"),
        "not a policy export: no manifest.json",
    ),
    "so101 command_limit: fast": (
        edit("backend: sim\ncamera", "backend: so101\ncamera").replace(
            "command_limit: 3.0", "command_limit: fast"
        ),
        "shield.command_limit: 'fast'",
    ),
    "so101 command_limit: true": (
        edit("backend: sim\ncamera", "backend: so101\ncamera").replace(
            "command_limit: 3.0", "command_limit: true"
        ),
        "shield.command_limit: True",
    ),
    "so101 command_limit: [1, 2]": (
        edit("backend: sim\ncamera", "backend: so101\ncamera").replace(
            "command_limit: 3.0", "command_limit: [1, 2]"
        ),
        "shield.command_limit: [1, 2]",
    ),
    "phrase with an escape": (
        edit(
            "  namer:    {device: CPU, cadence: reset}",
            '  namer:    {device: CPU, cadence: reset, options: {phrase: "box\\x1b[2J"}}',
        ),
        "workloads.namer.options.phrase",
    ),
    # -- server
    "port: true": (edit("port: 8000", "port: true"), "server.port: True"),
    "port: eighty": (edit("port: 8000", "port: eighty"), "server.port: 'eighty'"),
    "port: 70000": (edit("port: 8000", "port: 70000"), "server.port: 70000"),
    "token_env: 123": (edit("token_env: EDGE_RUNTIME_TOKEN", "token_env: 123"), "server.token_env: 123"),
    "token_env: a b": (edit("token_env: EDGE_RUNTIME_TOKEN", "token_env: 'a b'"), "server.token_env"),
    "max_streams: 0": (edit("port: 8000", "port: 8000\n  max_streams: 0"), "server.max_streams: 0"),
    "docs: 1": (edit("port: 8000", "port: 8000\n  docs: 1"), "server.docs: 1"),
    "host: 5": (edit("host: 127.0.0.1", "host: 5"), "server.host: 5"),
    "host with a NUL": (
        edit("host: 127.0.0.1", 'host: "127.0.0.1\\0"'),
        "server.host: '127.0.0.1\\x00': must be a host",
    ),
    "host with a space": (edit("host: 127.0.0.1", "host: 127.0.0.1 evil"), "server.host"),
}


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_every_malformed_map_is_one_line_and_exit_2(tmp_path, capsys, name):
    content, expected = CORPUS[name]
    path = tmp_path / "bad.yaml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    code = cli_main(["run", "--device-map", str(path), "--episodes", "1", "--no-realtime", "--no-server"])
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code == 2, f"accepted ({name}): {out[-300:]}"
    assert len(lines) == 1 and len(lines[0]) < 600, lines
    assert str(path) in lines[0] and expected in lines[0], lines[0]
    assert "Traceback" not in err


def test_the_corpus_is_large():
    assert len(CORPUS) >= 102
