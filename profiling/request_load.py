"""`python -m profiling.request_load`: does HTTP load on the status server change the loop's timing?

Runs `edge-runtime run` (real time, the default map, the same seed) twice, in turn, as a child
process: once with no clients, once while threads hammer `/status` and `/metrics` as fast as they
can and `--streams` clients hold `/events` open (past the cap they get 503 and retry). It then
times a `POST /control/stop` under that load. Reports each run's loop jitter and barrier and step
p50/p99 from `--summary-json`, the request rate achieved, and the stop's answer time.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _hammer(port: int, stop: threading.Event, counter: list[int]) -> None:
    paths = ("/status", "/metrics")
    conn = None
    i = 0
    while not stop.is_set():
        try:
            if conn is None:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            conn.request("GET", paths[i % 2])
            conn.getresponse().read()
            counter[0] += 1
            i += 1
        except (OSError, http.client.HTTPException):
            conn = None
            time.sleep(0.05)


def _stream(port: int, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
                s.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
                while not stop.is_set() and s.recv(65536):
                    pass
        except OSError:
            time.sleep(0.1)


def _stop_once(port: int, token: str) -> float:
    t0 = time.monotonic()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("POST", "/control/stop", headers={"Authorization": f"Bearer {token}"})
    conn.getresponse().read()
    return (time.monotonic() - t0) * 1e3


def one_run(episodes: int, seed: int, load: bool, threads: int, streams: int) -> dict:
    port, token = _free_port(), "load-test"
    summary = Path(tempfile.mkdtemp()) / "summary.json"
    env = {**os.environ, "EDGE_RUNTIME_TOKEN": token}
    cmd = [
        sys.executable,
        "-m",
        "edge_runtime.app.cli",
        "run",
        "--episodes",
        str(episodes),
        "--seed",
        str(seed),
    ]
    cmd += ["--port", str(port), "--summary-json", str(summary), "--log-dir", str(summary.parent)]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    stop, counter, workers = threading.Event(), [0], []
    stop_ms = None
    try:
        for line in child.stdout:
            if line.startswith("status: "):
                break
        t0 = time.monotonic()
        if load:
            workers = [
                threading.Thread(target=_hammer, args=(port, stop, counter), daemon=True)
                for _ in range(threads)
            ]
            workers += [
                threading.Thread(target=_stream, args=(port, stop), daemon=True) for _ in range(streams)
            ]
            for w in workers:
                w.start()
            time.sleep(3.0)
            stop_ms = _stop_once(port, token)
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
            conn.request("POST", "/control/resume", headers={"Authorization": f"Bearer {token}"})
            conn.getresponse().read()
        child.stdout.read()
        child.wait(timeout=600)
        elapsed = time.monotonic() - t0
    finally:
        stop.set()
        if child.poll() is None:
            child.kill()
            child.wait()
    doc = json.loads(summary.read_text())
    lat = doc["latency"]
    return {
        "load": load,
        "requests_per_s": counter[0] / elapsed if load else 0.0,
        "stop_answer_ms": stop_ms,
        "jitter_p50_ms": doc["jitter"]["p50_ms"],
        "jitter_p99_ms": doc["jitter"]["p99_ms"],
        "barrier_p50_ms": lat["barrier"]["p50_ms"],
        "barrier_p99_ms": lat["barrier"]["p99_ms"],
        "step_p50_ms": lat["step"]["p50_ms"],
        "step_p99_ms": lat["step"]["p99_ms"],
        "overruns": doc["counters"]["overruns"],
        "holds": doc["counters"]["holds"],
        "steps": doc["counters"]["steps"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m profiling.request_load", description=__doc__)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=8, help="clients hammering /status and /metrics")
    p.add_argument("--streams", type=int, default=50, help="clients holding /events open")
    p.add_argument("--json", type=Path, help="write the result here")
    args = p.parse_args(argv)
    rows = [one_run(args.episodes, args.seed, load, args.threads, args.streams) for load in (False, True)]
    result = {
        "command": "python -m profiling.request_load " + " ".join(sys.argv[1:] if argv is None else argv),
        "runs": rows,
    }
    for r in rows:
        print(
            f"{'under load' if r['load'] else 'no clients':10s}  {r['requests_per_s']:7.0f} req/s  "
            f"jitter p50/p99 {r['jitter_p50_ms']:.2f}/{r['jitter_p99_ms']:.2f} ms  "
            f"barrier {r['barrier_p50_ms']:.3f}/{r['barrier_p99_ms']:.3f} ms  "
            f"step {r['step_p50_ms']:.2f}/{r['step_p99_ms']:.2f} ms  overruns {r['overruns']}  "
            f"holds {r['holds']} of {r['steps']}"
            + (f"  stop answered in {r['stop_answer_ms']:.1f} ms" if r["stop_answer_ms"] is not None else "")
        )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
