"""`profile --workload planner`: the planned way around, timed on the benchmark's blocked scenes.

Each request is one blocked scene of `--seed`: from its start pose to its goal, against the still
hazard's exact ellipsoid as a tracked estimate (the fit radius and its growth). Reported: planning
time p50/p99 (all attempts together, as the recovery waits for it), the share of requests that
found a path, the validity checks spent, and each found path's joint-space length against the
direct sweep's (the same max-over-joints measure the recovery's speed cap uses).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.hazard_sources import HazardEstimate
from edge_runtime.planner import JointPathPlanner
from edge_runtime.scenes import INITS_PER_SCENE, hazard_local_ellipsoid, make_episode, probe_shield
from hardware.sim.world import SimWorld


def problems(seed: int, count: int) -> list[tuple[np.ndarray, np.ndarray, HazardEstimate]]:
    """The first `count` blocked scenes of `seed`: (start, goal, estimate)."""
    out, sid = [], 0
    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    while len(out) < count:
        ep = make_episode(seed, sid * INITS_PER_SCENE)
        sid += 1
        if ep.scene.clear:
            continue
        world = SimWorld(ep.scene.spec, ep.motion("stationary"))
        world.reset(ep.q_start)
        local = hazard_local_ellipsoid(world.model, world.hazard_body)
        world.close()
        ell = local.transformed(np.eye(3), np.array(world.hazard_position()))
        unc = dmap.uncertainty
        out.append((ep.q_start, ep.q_goal, HazardEstimate(ell, np.zeros(3), unc.fit_radius, unc.growth_mps)))
    return out


def run(n: int, seed: int, progress: Callable[[int, int, str], None]) -> tuple[dict, Callable[[], object]]:
    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    kin = probe_shield().kin
    planner = JointPathPlanner(dmap.shield, dmap.planner, kin.lower, kin.upper)
    cases = problems(seed, n)
    ms, checks, ratios, found = [], [], [], 0
    for i, (q0, goal, est) in enumerate(cases, 1):
        plan = planner.plan(q0, goal, est)
        ms.append(plan.ms)
        checks.append(plan.checks)
        if plan.found:
            found += 1
            ratios.append(plan.length_rad / float(np.max(np.abs(goal - q0))))
        progress(i, len(cases), "planner")
    result = {
        "implementation": f"OMPL {dmap.planner.algorithm}, {dmap.planner.attempts} seeded attempts, "
        f"at most {dmap.planner.max_checks} checks each",
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "n": len(ms),
        "samples_ms": ms,
        "found": found,
        "checks_p50": float(np.median(checks)),
        "length_ratio_p50": float(np.median(ratios)) if ratios else None,
        "length_ratio_max": float(np.max(ratios)) if ratios else None,
    }
    q0, goal, est = cases[0]
    return result, lambda: planner.plan(q0, goal, est)


def markdown(r: dict) -> str:
    ratio = (
        "-"
        if r["length_ratio_p50"] is None
        else f"{r['length_ratio_p50']:.2f} (max {r['length_ratio_max']:.2f})"
    )
    return (
        f"Planner: {r['found']} of {r['n']} blocked scenes planned; {r['checks_p50']:.0f} validity checks "
        f"at the median; path length over the direct sweep's, median {ratio}."
    )
