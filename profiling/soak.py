"""Soak: run the simulated robot loop in real time for a while and watch resident memory.

    python -m profiling.soak --minutes 30 --json profiling/results/soak.json

Episodes follow one another (a new scene each); the status server runs beside them and is
polled like a dashboard would be. RSS is sampled every --sample seconds; growth is measured from
the end of --warmup minutes to the end. Per-episode logs go to a temporary folder and are
rotated by the runner (last 50 kept).

RSS is read between episodes (after the runner returns freed heap), because a scene's compile
briefly holds a few hundred MB: sampled mid-episode, that transient would read as growth.
Growth is the median of the last five between-episode readings minus the median of the first
five after warm-up.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import psutil

from edge_runtime.app.run_log import RunLog
from edge_runtime.app.session import Session
from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.server.app import StatusServer, create_app


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m profiling.soak", description=__doc__)
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--warmup", type=float, default=3.0, help="minutes before the baseline sample")
    p.add_argument("--sample", type=float, default=30.0, help="seconds between RSS samples")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)

    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    log_dir = Path(tempfile.mkdtemp(prefix="soak-logs-"))
    run_log = RunLog(log_dir)
    run = Session(dmap, realtime=True, seed=0, run_log=run_log)
    run.describe_devices()
    server = StatusServer(create_app(run.tel, None, run.request_halt, run.request_resume), "127.0.0.1", 0)
    server.start()
    proc = psutil.Process()
    samples: list[tuple[float, int]] = []
    t0 = time.monotonic()
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(args.sample):
            urllib.request.urlopen(f"http://127.0.0.1:{server.port}/status").read()
            samples.append((time.monotonic() - t0, proc.memory_info().rss))
            if time.monotonic() - t0 > 60 * args.minutes:
                run.request_exit()
                return

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    from edge_runtime.app.memory import release_heap

    between: list[tuple[float, int]] = []
    k = 0
    while not run.stop_event.is_set():
        run.run_episode(k)
        release_heap()
        between.append((time.monotonic() - t0, proc.memory_info().rss))
        k += 1
    stop.set()
    server.stop()
    import numpy as np

    base = [rss for t, rss in between if t >= 60 * args.warmup]
    growth = (np.median(base[-5:]) - np.median(base[:5])) / 2**20 if len(base) >= 10 else float("nan")
    s = run.tel.snapshot()
    result = {
        "command": "python -m profiling.soak " + " ".join(sys.argv[1:] if argv is None else argv),
        "minutes": args.minutes,
        "episodes": k,
        "steps": s["counters"]["steps"],
        "rss_mib_after_warmup": float(np.median(base[:5])) / 2**20 if base else None,
        "rss_mib_end": float(np.median(base[-5:])) / 2**20 if base else None,
        "rss_growth_mib_after_warmup": float(growth),
        "rss_mib_peak_mid_episode": max(r for _, r in samples) / 2**20 if samples else None,
        "jitter_p99_ms": s["jitter"]["p99_ms"],
        "barrier": s["latency"].get("barrier"),
        "overruns": s["counters"]["overruns"],
        "log_files_kept": len(run_log.episodes()),
        "between_episodes": [[round(t, 1), rss] for t, rss in between],
        "samples": [[round(t, 1), rss] for t, rss in samples],
    }
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
