"""The policy served by lerobot's own PolicyServer (async inference, gRPC) on 127.0.0.1.

The server tests need lerobot's async inference importable here (lerobot 0.6 on Python 3.12: CI
runs this file in `.venv-lerobot`, where `pip install -e .` put the runtime too); elsewhere they
skip. The allowlist and option tests run everywhere.
"""

import json
import os
import pickle
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import require_lerobot_async

from edge_runtime.device_map import DEVICE_MAPS_DIR, DeviceMapError, load_device_map
from edge_runtime.policy.lerobot_async import load_answer
from edge_runtime.policy.observation import ImageFeed, Observation

ROOT = Path(__file__).resolve().parents[1]


def test_an_answer_that_is_not_timed_actions_is_refused():
    class Exploit:
        def __reduce__(self):
            return (os.system, ("echo owned",))

    with pytest.raises(pickle.UnpicklingError, match="refused"):
        load_answer(pickle.dumps(Exploit()))
    with pytest.raises(pickle.UnpicklingError, match=r"builtins\.eval"):
        load_answer(pickle.dumps([eval]))


def test_an_answer_whose_tensors_would_expand_is_refused_before_they_exist():
    """Allowed classes only, yet hostile: a 1-value storage viewed as 10**8 values (stride 0)
    would allocate 800 MB when turned into numbers; the sizes are checked from the pickle."""
    torch = pytest.importorskip("torch", reason="the answers are pickled torch tensors")
    import psutil

    from edge_runtime.policy.lerobot_async import MAX_ANSWER_BYTES

    hostile = pickle.dumps([torch.zeros(1).expand(100_000_000)])
    assert len(hostile) < 4096
    rss = psutil.Process().memory_info().rss
    with pytest.raises(pickle.UnpicklingError, match="100000000 values"):
        load_answer(hostile)
    assert psutil.Process().memory_info().rss - rss < 50e6
    with pytest.raises(pickle.UnpicklingError, match=r"stride \(0,\)"):
        load_answer(pickle.dumps([torch.zeros(1).expand(6)]))
    with pytest.raises(pickle.UnpicklingError, match="10000 values"):
        load_answer(pickle.dumps([torch.zeros(10_000)]))
    with pytest.raises(pickle.UnpicklingError, match="shape"):
        load_answer(pickle.dumps([torch.zeros(3, 2)]))
    with pytest.raises(pickle.UnpicklingError, match="stride"):
        load_answer(pickle.dumps([torch.arange(12.0)[::2]]))
    with pytest.raises(pickle.UnpicklingError, match="not a list of at most"):
        load_answer(pickle.dumps([torch.zeros(6)] * 1001))
    with pytest.raises(pickle.UnpicklingError, match="bytes"):
        load_answer(b"\x80" * (MAX_ANSWER_BYTES + 1))
    (ok,) = load_answer(pickle.dumps([torch.arange(6.0)]))
    assert ok.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


def test_the_remote_map_validates_and_bad_values_name_their_key(tmp_path):
    dmap = load_device_map(DEVICE_MAPS_DIR / "sim-remote.yaml")
    opts = dmap.policy_options
    assert opts.kind == "lerobot-async" and opts.server == "127.0.0.1:8080"
    assert opts.prefetch() == 25  # chunk_size_threshold 0.5 of 50 actions
    doc = yaml.safe_load((DEVICE_MAPS_DIR / "sim-remote.yaml").read_text())
    for key, value in (("server", "no-port"), ("chunk_size_threshold", 1.5), ("timeout_ms", 0)):
        bad = json.loads(json.dumps(doc))
        bad["workloads"]["policy"]["options"][key] = value
        path = tmp_path / f"{key}.yaml"
        path.write_text(yaml.safe_dump(bad))
        with pytest.raises(DeviceMapError, match=f"workloads.policy.options.{key}"):
            load_device_map(path)


# -- against lerobot's PolicyServer ------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PolicyServerProcess:
    """`python -m lerobot.async_inference.policy_server` on 127.0.0.1, killed when done."""

    def __init__(self, port: int, latency_s: float = 0.0) -> None:
        self.port, self.latency_s, self.proc = port, latency_s, None

    def start(self) -> "PolicyServerProcess":
        cmd = [sys.executable, "-m", "lerobot.async_inference.policy_server", "--host=127.0.0.1"]
        cmd += [f"--port={self.port}", "--fps=20", f"--inference_latency={self.latency_s}"]
        cmd += ["--obs_queue_timeout=5"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd="/tmp")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return self
            if self.proc.poll() is not None:
                raise RuntimeError("the PolicyServer exited at start")
            time.sleep(0.2)
        raise RuntimeError("the PolicyServer did not listen within 60 s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)


@pytest.fixture
def server():
    require_lerobot_async()
    started: list[PolicyServerProcess] = []

    def start(port: int | None = None, latency_s: float = 0.0) -> PolicyServerProcess:
        s = PolicyServerProcess(port or _free_port(), latency_s).start()
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


def _remote_map(tmp_path, port: int, policy_dir: Path, **options) -> Path:
    doc = yaml.safe_load((DEVICE_MAPS_DIR / "sim-remote.yaml").read_text())
    opts = doc["workloads"]["policy"]["options"]
    opts.update(server=f"127.0.0.1:{port}", policy_type="act", pretrained=str(policy_dir))
    opts.update({"server_device": "cpu", "actions_per_chunk": 20, **options})
    path = tmp_path / "device_maps" / "remote.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.slow
def test_a_whole_episode_with_the_policy_on_the_policy_server(tmp_path, tiny_act, server, capsys):
    from edge_runtime.app.cli import main

    srv = server()
    summary = tmp_path / "run.json"
    dmap = _remote_map(tmp_path, srv.port, tiny_act)
    args = ["--episodes", "1", "--no-server", "--seed", "5", "--summary-json", str(summary)]
    code = main(["run", "--device-map", str(dmap), *args])
    out, err = capsys.readouterr()
    assert code == 0, f"{out[-1500:]}\n{err[-1500:]}"
    assert f"lerobot PolicyServer at 127.0.0.1:{srv.port} (act" in out
    doc = json.loads(summary.read_text())
    c, lat = doc["counters"], doc["latency"]
    assert c["steps"] > 50 and lat["policy"]["count"] >= 3
    # Every answered call carries the server's timing; a call that failed (a timeout on a loaded
    # machine) is counted as a policy error instead.
    assert lat["policy_server"]["count"] + c["policy_errors"] == lat["policy"]["count"]
    assert lat["policy_server"]["count"] >= 3
    assert lat["barrier"]["count"] + c["holds"] == c["steps"]  # every action went through the shield
    # The loop never waits on the network: a step that did would last a round trip. Measured in
    # the same run, so that a loaded machine slows both alike.
    assert lat["step"]["p50_ms"] < 0.5 * lat["policy"]["p50_ms"]
    # A chunk round trip is longer than a step, so the fresh chunk after the start and after each
    # recovery's restart lands a step or two late (more on a loaded machine, where the server
    # computes slower): each such step is a hold, never a step on a stale chunk.
    assert c["holds"] >= c["chunks_late"]
    assert c["holds"] - c["chunks_late"] <= c["steps"] // 50


@pytest.mark.slow
def test_a_server_that_is_down_at_start_is_one_line_and_exit_2(tmp_path, tiny_act, capsys):
    require_lerobot_async()
    from edge_runtime.app.cli import main

    dmap = _remote_map(tmp_path, _free_port(), tiny_act, timeout_ms=500)
    assert main(["run", "--device-map", str(dmap), "--no-server"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "policy server 127.0.0.1:" in err[0] and "no answer within" in err[0]


@pytest.mark.slow
def test_a_server_lost_mid_run_holds_reconnects_with_backoff_and_resumes(tiny_act, server):
    from edge_runtime.policy.lerobot_async import (
        LerobotAsyncClient,
        LerobotAsyncPolicy,
        RemotePolicyOptions,
        RemotePolicyUnavailable,
    )

    srv = server()
    now = {"t": 0.0}
    opts = RemotePolicyOptions(f"127.0.0.1:{srv.port}", "act", str(tiny_act), 20, timeout_ms=3000)
    client = LerobotAsyncClient(opts, (96, 128, 3), clock=lambda: now["t"])
    client.connect(timeout_s=30)
    policy = LerobotAsyncPolicy(client, "move past the object")
    frame = np.zeros((96, 128, 3), np.uint8)
    q = Observation(np.zeros(5), ImageFeed(lambda: frame, lambda: [frame]))
    chunk = policy(q)
    assert chunk.actions.shape == (20, 5) and np.all(np.isfinite(chunk.actions))
    srv.stop()
    with pytest.raises(RemotePolicyUnavailable, match="reconnects"):
        policy(q)
    with pytest.raises(RemotePolicyUnavailable, match=r"reconnecting in 0\.2"):
        policy(q)  # within the backoff: fails at once, without touching the network
    for wait in ("0.2", "0.5", "1.0"):  # each failed reconnect doubles the next wait
        now["t"] += 2.0
        with pytest.raises(RemotePolicyUnavailable, match="no answer"):
            policy(q)
        with pytest.raises(RemotePolicyUnavailable, match=f"reconnecting in {re.escape(wait)}"):
            policy(q)
    server(port=srv.port)  # back, on the same address
    now["t"] += 1.0
    chunk = policy(q)  # a fresh handshake, then the chunk
    assert client.reconnects == 1 and chunk.actions.shape == (20, 5)


@pytest.mark.slow
def test_a_slow_server_gives_late_chunks_while_the_loop_keeps_its_period(tmp_path, tiny_act, server):
    from edge_runtime.app.cli import main

    srv = server(latency_s=0.4)  # each chunk takes 0.4 s; 6 actions cover only 0.3 s
    dmap = _remote_map(tmp_path, srv.port, tiny_act, actions_per_chunk=6, chunk_size_threshold=0.0)
    summary = tmp_path / "run.json"
    args = ["--episodes", "1", "--no-server", "--seed", "5", "--summary-json", str(summary)]
    assert main(["run", "--device-map", str(dmap), *args]) == 0
    doc = json.loads(summary.read_text())
    c = doc["counters"]
    assert c["chunks_late"] > 10  # the arm held, counted, while chunks were late
    assert doc["latency"]["step"]["p50_ms"] < 10 and c["overruns"] <= c["steps"] // 50  # the period held
