"""`kind: lerobot`: a local lerobot checkpoint served by a PolicyServer the run starts, supervises
and stops on 127.0.0.1, with torch outside the loop process.

The episode and supervision tests need lerobot's async inference (lerobot 0.6, Python 3.12: CI
runs this file in `.venv-lerobot`); the refusals run everywhere.
"""

import json
import os
import signal
import socket
import stat
import time
from pathlib import Path

import pytest
import yaml
from conftest import require_lerobot_async

from edge_runtime.app.cli import main
from edge_runtime.device_map import DEVICE_MAPS_DIR
from edge_runtime.policy.lerobot_async import RemotePolicyUnavailable
from edge_runtime.policy.local_server import LocalPolicyServer

ROOT = Path(__file__).resolve().parents[1]


def _map(tmp_path, checkpoint: Path, **options) -> Path:
    doc = yaml.safe_load((DEVICE_MAPS_DIR / "sim-lerobot.yaml").read_text())
    doc["workloads"]["policy"]["options"].update(pretrained=str(checkpoint), **options)
    path = tmp_path / "device_maps" / "lerobot.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(yaml.safe_dump(doc))
    return path


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_a_folder_that_is_no_checkpoint_is_one_line_and_exit_2(tmp_path, capsys):
    code = main(["run", "--device-map", str(_map(tmp_path, tmp_path / "nothing")), "--no-server"])
    err = capsys.readouterr().err
    assert code == 2
    assert "workloads.policy.options.pretrained" in err and "not a lerobot checkpoint" in err


def test_a_server_that_exits_at_start_says_why(tmp_path):
    """An interpreter without lerobot's async inference: the child's own last words, not a hang."""
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\necho 'No module named lerobot.async_inference' >&2\nexit 3\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    server = LocalPolicyServer(str(fake), log_path=tmp_path / "server.log", start_timeout_s=30)
    with pytest.raises(
        RemotePolicyUnavailable, match=r"exited with code 3 at start: No module named lerobot"
    ):
        server.start()
    assert not server.alive()


@pytest.mark.slow
def test_the_server_ends_with_the_process_that_started_it_even_without_exit_handlers(tmp_path):
    """A benchmark worker its pool terminates, or a run killed outright, runs no atexit handler:
    the kernel ends the server then (Linux's parent-death signal), not a leaked child."""
    import subprocess
    import sys

    fake = tmp_path / "python"  # listens where it is told, as lerobot's server does, and waits
    fake.write_text(
        "#!" + sys.executable + "\n"
        "import socket, sys, time\n"
        "port = int([a for a in sys.argv if a.startswith('--port=')][0].split('=')[1])\n"
        "s = socket.socket(); s.bind(('127.0.0.1', port)); s.listen(); time.sleep(120)\n"
    )
    fake.chmod(0o755)
    starter = (
        "import os, sys\n"
        "from edge_runtime.policy.local_server import LocalPolicyServer\n"
        f"server = LocalPolicyServer({str(fake)!r}, start_timeout_s=60).start()\n"
        "print(server.proc.pid, flush=True)\n"
        "os._exit(0)\n"  # no atexit, no stop()
    )
    out = subprocess.run([sys.executable, "-c", starter], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    pid = int(out.stdout.split()[0])
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"the server {pid} outlived the process that started it")
    finally:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_local_act_checkpoint_drives_the_shielded_arm_and_its_server_goes_with_the_run(
    tmp_path, tiny_act, capsys
):
    summary = tmp_path / "run.json"
    args = ["--episodes", "1", "--no-server", "--seed", "5", "--summary-json", str(summary)]
    code = main(["run", "--device-map", str(_map(tmp_path, tiny_act)), *args])
    out, err = capsys.readouterr()
    assert code == 0, f"{out[-1500:]}\n{err[-1500:]}"
    assert "lerobot PolicyServer started here at 127.0.0.1:" in out
    port = int(out.split("started here at 127.0.0.1:")[1].split()[0])
    doc = json.loads(summary.read_text())
    c, lat = doc["counters"], doc["latency"]
    assert c["steps"] > 50 and lat["policy_server"]["count"] >= 3
    assert lat["barrier"]["count"] + c["holds"] == c["steps"]  # every action went through the shield
    assert lat["step"]["p50_ms"] < 0.5 * lat["policy"]["p50_ms"]  # the loop never waits on torch
    assert c["holds"] - c["chunks_late"] <= c["steps"] // 50
    assert not _listening(port)  # the run's end took its server with it


@pytest.mark.slow
def test_a_server_that_dies_mid_run_is_started_again(tmp_path):
    require_lerobot_async()
    server = LocalPolicyServer(log_path=tmp_path / "server.log", restarts=1).start()
    try:
        first = server.proc.pid
        os.killpg(first, signal.SIGKILL)  # the child and anything it started
        deadline = time.monotonic() + 120
        while not (server.restarts == 1 and _listening(server.port)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert server.restarts == 1 and server.proc.pid != first and _listening(server.port)
        assert server.exits and server.exits[0].startswith("exited with code -9")
    finally:
        server.stop()
    assert not server.alive() and not _listening(server.port)
