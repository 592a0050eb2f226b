"""`profile --workload chunk`: the chunk pass's time per chunk, on chunks from benchmark episodes.

The inputs are what the pass saw in the loop: `deployed-chunk` episodes of the given seed run
through the one episode driver (off the clock), and every chunk the policy proposed is kept with
the measured joints and the hazard estimate it was checked against. Each is then timed again in
isolation: the compiled pass back to back, the same after a 50 ms sleep (as the 20 Hz loop leaves
between requests), and the numpy reference on the same inputs, so the speed-up is a ratio within
one run. The in-loop figures (what the episodes themselves measured) come alongside.

Two sizes: the benchmark's scripted chunks (10 waypoints) and pi0.5-sized chunks (50 waypoints,
the waypoint policy's plan from the same states), which is what guidance projects at each guided
flow step. The pass's target is 5 ms p99 per chunk on the CPU.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from edge_runtime.policy.observation import Observation
from edge_runtime.robots import so101

CONDITIONS = ("stationary", "shuttle300", "escape150")
TARGET_P99_MS = 5.0
PI05_CHUNK = 50


def capture(seed: int, episodes: int) -> tuple[list[tuple], list[float], object]:
    """(q0, targets, estimate) of every chunk the pass saw in `episodes` deployed-chunk episodes
    (keys 0.., the conditions in turn), the in-loop times, and the driver's chunk-pass config."""
    from edge_runtime.shield.chunk_pass import ChunkPass

    from .episodes import driver, run_episode

    inputs: list[tuple] = []

    class Recording(ChunkPass):
        def correct(self, q0, targets, estimate):
            inputs.append((np.array(q0, dtype=float), np.array(targets, dtype=float), estimate))
            return super().correct(q0, targets, estimate)

    drv = driver()
    drv.chunk_passes.clear()
    original = drv.chunk_pass_for

    def recording_pass(shield):
        key = id(shield)
        if key not in drv.chunk_passes:
            drv.chunk_passes[key] = Recording(shield.config, drv.dmap.chunk_pass, shield.robot)
        return drv.chunk_passes[key]

    drv.chunk_pass_for = recording_pass
    in_loop: list[float] = []
    try:
        for i in range(episodes):
            r = run_episode(seed, i // len(CONDITIONS), CONDITIONS[i % len(CONDITIONS)], "deployed-chunk")
            in_loop.extend(r.chunk_pass_ms)
    finally:
        drv.chunk_pass_for = original
        drv.chunk_passes.clear()
    return inputs, in_loop, drv.dmap


def _stats(ms: list[float]) -> dict:
    p50, p99 = np.percentile(ms, (50, 99))
    return {"n": len(ms), "p50_ms": float(p50), "p99_ms": float(p99), "max_ms": float(np.max(ms))}


def run(
    n: int,
    seed: int,
    progress: Callable[[int, int, str], None] | None = None,
    paced_n: int = 300,
    episodes: int = 6,
    pace_s: float = 0.05,
) -> tuple[dict, Callable[[], object]]:
    from edge_runtime.policy.scripted import WaypointPolicy
    from edge_runtime.shield.chunk_pass import ChunkPass

    inputs, in_loop, dmap = capture(seed, episodes)
    if not inputs:
        raise RuntimeError(f"no chunk reached the chunk pass in {episodes} episodes of seed {seed}")
    config = replace(dmap.chunk_pass, enabled=True)
    compiled = ChunkPass(dmap.shield, replace(config, kernel="compiled"), so101())
    reference = ChunkPass(dmap.shield, replace(config, kernel="numpy"), so101())
    # pi0.5-sized chunks: the waypoint policy's 50-step plan from each state, towards its own end
    long_inputs = []
    for q0, targets, est in inputs:
        plan = WaypointPolicy(targets[-1] + 4.0 * (targets[-1] - q0), dt=dmap.period, chunk=PI05_CHUNK)
        long_inputs.append((q0, plan(Observation(q0)).actions, est))

    def timed(cp: ChunkPass, chosen: list[tuple], count: int, label: str, pace: float = 0.0):
        for q0, targets, est in chosen[:5]:  # warm: compiled code, solver, caches
            cp.correct(q0, targets, est)
        times, statuses = [], []
        for i in range(count):
            q0, targets, est = chosen[i % len(chosen)]
            if pace:
                time.sleep(pace)
            t0 = time.perf_counter()
            r = cp.correct(q0, targets, est)
            times.append((time.perf_counter() - t0) * 1e3)
            statuses.append(r.status)
            if progress is not None:
                progress(i + 1, count, label)
        return times, statuses

    ours, statuses = timed(compiled, inputs, n, "chunk pass")
    numpy_ms, _ = timed(reference, inputs, min(n, 500), "chunk pass (numpy)")
    paced_ms = timed(compiled, inputs, paced_n, "chunk pass (paced)", pace_s)[0] if paced_n else []
    long_ms, long_status = timed(compiled, long_inputs, min(n, 500), "chunk pass (50 wp)")
    main, ref = _stats(ours), _stats(numpy_ms)
    counts = {s: statuses.count(s) for s in sorted(set(statuses))}
    result = {
        "workload": "chunk",
        "implementation": "chunk pass, compiled geometry (numba) + DAQP, on deployed-chunk episodes' chunks",
        "device": "CPU",
        "seed": seed,
        "episodes": episodes,
        "chunks": len(inputs),
        "waypoints": int(np.median([len(t) for _, t, _ in inputs])),
        "n": main["n"],
        "p50_ms": main["p50_ms"],
        "p99_ms": main["p99_ms"],
        "max_ms": main["max_ms"],
        "statuses": counts,
        "target_p99_ms": TARGET_P99_MS,
        "meets_target": main["p99_ms"] <= TARGET_P99_MS,
        "paced": {"pace_ms": 1e3 * pace_s, **_stats(paced_ms)} if paced_ms else {},
        "numpy_reference": ref,
        "speedup_p50": ref["p50_ms"] / main["p50_ms"],
        "speedup_p99": ref["p99_ms"] / main["p99_ms"],
        "in_loop": _stats(in_loop) if in_loop else {},
        "pi05_sized": {
            "waypoints": PI05_CHUNK,
            **_stats(long_ms),
            "statuses": {s: long_status.count(s) for s in sorted(set(long_status))},
        },
        "samples_ms": ours,
    }
    q0, targets, est = inputs[0]
    return result, lambda: compiled.correct(q0, targets, est)


def markdown(r: dict) -> str:
    def row(label: str, s: dict) -> str:
        return f"| {label} | {s['n']} | {s['p50_ms']:.3f} | {s['p99_ms']:.3f} | {s['max_ms']:.3f} |"

    lines = [
        f"Chunk pass on {r['chunks']} chunks ({r['waypoints']} waypoints) from {r['episodes']} "
        f"deployed-chunk episodes of seed {r['seed']}; statuses {r['statuses']}.",
        "",
        "| | n | p50 (ms) | p99 (ms) | max (ms) |",
        "|---|---:|---:|---:|---:|",
        row("compiled, back to back", {k: r[k] for k in ("n", "p50_ms", "p99_ms", "max_ms")}),
    ]
    if r["paced"]:
        lines.append(row(f"compiled, after a {r['paced']['pace_ms']:.0f} ms sleep", r["paced"]))
    lines.append(row("numpy reference", r["numpy_reference"]))
    if r["in_loop"]:
        lines.append(row("in the loop (the episodes' own figures)", r["in_loop"]))
    lines.append(row(f"compiled, {r['pi05_sized']['waypoints']} waypoints (pi0.5's chunk)", r["pi05_sized"]))
    verdict = "meets" if r["meets_target"] else "misses"
    lines += [
        "",
        f"Compiled vs numpy: {r['speedup_p50']:.1f}x at p50, {r['speedup_p99']:.1f}x at p99. "
        f"Target {r['target_p99_ms']:.0f} ms p99 per chunk: {verdict} it ({r['p99_ms']:.2f} ms).",
    ]
    return "\n".join(lines)
