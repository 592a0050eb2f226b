"""Guidance inside pi0.5's flow loop: what it costs per call and what it changes, on random weights.

`python -m profiling.guidance_bench [--arch bench] [--calls 20] [--seed S] [--out DIR]`

pi0.5 of the given random-weight architecture (the `deployed` serving shape, its real chunk of 50
waypoints and 5 flow steps) is called with the same inputs and noise, unguided and guided, the
calls interleaved so that a slow spell of the machine hits both alike. The hazard is a 4 cm ball
3 cm above the gripper guard at the unguided chunk's middle waypoint; the action range (what the
normalization maps to [-1, 1]) is +-1 rad, as random weights have no checkpoint statistics.
Reported: call p50/p99 with and without guidance, the projections' own time (`guide_ms`), the
chunk's lowest clearance over its margin unguided and guided, and the change against the chunk
pass's own correction of the finished unguided chunk. Random weights exercise the mechanics
only: there is no task, so nothing here says whether guidance helps a real policy.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from edge_runtime.robots import so101

from .policy_bench import DEFAULT_ARCH, _export_dir, _inputs, _pct

ACTION_RANGE_RAD = 1.0


def run(arch: str, calls: int, seed: int) -> dict:
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
    from edge_runtime.loop.hazard_estimate import HazardEstimate
    from edge_runtime.policy.pi05.config import SERVING_CONFIGS
    from edge_runtime.policy.pi05.guidance import ChunkGuide
    from edge_runtime.policy.pi05.joint_policy import Pi05JointPolicy
    from edge_runtime.policy.pi05.runtime import Pi05Runtime
    from edge_runtime.shield import Ellipsoid
    from edge_runtime.shield.chunk_pass import ChunkPass, ChunkPassConfig

    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    cp = ChunkPass(dmap.shield, ChunkPassConfig(enabled=True, guidance=True), so101())
    steps = SERVING_CONFIGS["deployed"]["steps"]
    rt = Pi05Runtime(_export_dir("deployed", "f32", seed, arch), precision="f32", steps=steps)
    inputs = _inputs(rt, seed)
    rng = (np.full(cp.n, -ACTION_RANGE_RAD), np.full(cp.n, ACTION_RANGE_RAD))

    def to_joint(u: np.ndarray) -> np.ndarray:
        return Pi05JointPolicy.from_unit(u, rng)

    def to_unit(x: np.ndarray) -> np.ndarray:
        return Pi05JointPolicy.to_unit(x, rng)

    q0 = np.zeros(cp.n)
    plain = to_joint(np.clip(rt.sample(*inputs).actions[:, : cp.n], -1.0, 1.0))
    pos, _, _ = cp.shield.guard_kinematics(plain[len(plain) // 2])
    ball = HazardEstimate(
        Ellipsoid(pos[0] + np.array([0.0, 0.0, 0.03]), np.eye(3), np.full(3, 0.04)), np.zeros(3), radius=0.005
    )
    hazard = cp.predict(ball, len(plain))

    def guide() -> ChunkGuide:
        return ChunkGuide(cp.project, q0, hazard, to_joint, to_unit, cp.n, cp.config.flow_times)

    for _ in range(2):  # warm both paths
        rt.sample(*inputs)
        rt.sample(*inputs, guide=guide())
    unguided, guided, guide_ms = [], [], []
    for _ in range(calls):
        unguided.append(rt.sample(*inputs).timing.call_ms)
        g = guide()
        out = rt.sample(*inputs, guide=g)
        guided.append(out.timing.call_ms)
        guide_ms.append(out.timing.guide_ms)
    guided_chunk = to_joint(np.clip(out.actions[:, : cp.n], -1.0, 1.0))

    def clearance(chunk: np.ndarray) -> float:
        h, _, _ = cp.evaluate(chunk, hazard)
        return float((h - hazard.margins[:, None]).min())

    posthoc = cp.project(q0, plain, hazard, bounds=rng)
    return {
        "arch": arch,
        "seed": seed,
        "calls": calls,
        "chunk_waypoints": len(plain),
        "flow_steps": steps,
        "flow_times": list(cp.config.flow_times),
        "guided_at": g.record.flow_times,
        "statuses": g.record.statuses,
        "unguided_call": _pct(unguided),
        "guided_call": _pct(guided),
        "guide": _pct(guide_ms),
        "overhead_p50_ms": float(np.median(guided) - np.median(unguided)),
        "clearance_unguided_mm": 1e3 * clearance(plain),
        "clearance_guided_mm": 1e3 * clearance(guided_chunk),
        "change_guided_rad": float(np.linalg.norm(guided_chunk - plain)),
        "change_chunk_pass_rad": float(np.linalg.norm(posthoc.targets - plain)),
        "chunk_pass_status": posthoc.status,
    }


def markdown(r: dict) -> str:
    return "\n".join(
        [
            f"pi0.5 `{r['arch']}` random weights, seed {r['seed']}: {r['chunk_waypoints']}-waypoint chunk, "
            f"{r['flow_steps']} flow steps, guided at t = {r['guided_at']} ({r['statuses']}); {r['calls']} "
            "interleaved calls each.",
            "",
            "| | p50 (ms) | p99 (ms) |",
            "|---|---:|---:|",
            f"| call, unguided | {r['unguided_call']['p50_ms']:.1f} | {r['unguided_call']['p99_ms']:.1f} |",
            f"| call, guided | {r['guided_call']['p50_ms']:.1f} | {r['guided_call']['p99_ms']:.1f} |",
            f"| of which the projections | {r['guide']['p50_ms']:.1f} | {r['guide']['p99_ms']:.1f} |",
            "",
            f"Lowest clearance over the margin: {r['clearance_unguided_mm']:.1f} mm unguided, "
            f"{r['clearance_guided_mm']:.1f} mm guided. Change: {r['change_guided_rad']:.3f} rad guided, "
            f"{r['change_chunk_pass_rad']:.3f} rad for the chunk pass on the finished unguided chunk "
            f"({r['chunk_pass_status']}).",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m profiling.guidance_bench", description=__doc__.split("\n")[0])
    p.add_argument("--arch", default=DEFAULT_ARCH, help="random-weight architecture (bench, tiny)")
    p.add_argument("--calls", type=int, default=20, help="timed calls, unguided and guided each")
    p.add_argument("--seed", type=int, default=0, help="weights, inputs and noise")
    p.add_argument("--out", type=Path, help="write guidance_cpu.json and .md here")
    args = p.parse_args(argv)
    if args.calls < 1:
        print(f"guidance_bench: --calls must be at least 1, got {args.calls}", file=sys.stderr)
        return 2
    r = run(args.arch, args.calls, args.seed)
    r["command"] = (
        f"python -m profiling.guidance_bench --arch {args.arch} --calls {args.calls} --seed {args.seed}"
    )
    print(markdown(r))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "guidance_cpu.json").write_text(json.dumps(r, indent=2) + "\n")
        (args.out / "guidance_cpu.md").write_text(f"`{r['command']}`\n\n{markdown(r)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
