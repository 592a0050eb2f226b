"""`profile --workload planner`: the planned way around, timed on the benchmark's blocked scenes.

Each request is one blocked scene of `--seed`: from its start pose to its goal, against the still
hazard's exact ellipsoid as a tracked estimate (the fit radius and its growth). Reported: planning
time p50/p99 (all attempts together, as the recovery waits for it), the share of requests that
found a path, the validity checks spent, and each found path's joint-space length against the
direct sweep's (the same max-over-joints measure the recovery's speed cap uses).

Then the question a planner beside the loop raises: does the 20 Hz path slow down? OMPL calls
back into Python for every validity check, so a planner thread competes with the loop for the
interpreter; the planner process `run` uses does not. The shield's step (the per-step barrier
program of the first problem, paced at the loop's period) is timed alone, then while a planner
thread plans the problems over and over, then beside the planner process doing the same, in the
same run; reported as p50/p99 of each and the ratio of the p99s to the step's alone.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from edge_runtime.bench.scenes import INITS_PER_SCENE, hazard_local_ellipsoid, make_episode, probe_shield
from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.loop.plan_worker import PlanProcess
from edge_runtime.loop.planner import JointPathPlanner
from edge_runtime.robots import so101_shield
from edge_runtime.shield.hazard_input import HazardInput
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
    planner = JointPathPlanner(dmap.shield, dmap.planner, kin.lower, kin.upper, dmap.recovery.speed)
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
        "implementation": f"OMPL {dmap.planner.algorithm}, up to {dmap.planner.attempts} seeded attempts "
        f"(until one no longer pays), at most {dmap.planner.max_checks} checks each",
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "n": len(ms),
        "samples_ms": ms,
        "found": found,
        "checks_p50": float(np.median(checks)),
        "length_ratio_p50": float(np.median(ratios)) if ratios else None,
        "length_ratio_max": float(np.max(ratios)) if ratios else None,
    }
    result["loop"] = step_beside_planner(dmap, planner, cases, progress)
    q0, goal, est = cases[0]
    return result, lambda: planner.plan(q0, goal, est)


def _beside(timed, plan_one, cases) -> tuple[list[float], list[int]]:
    """`timed()` while a thread plans the cases over and over; its times and the plans made."""
    stop = threading.Event()
    plans = [0]

    def plan_over_and_over() -> None:
        while not stop.is_set():
            plan_one(*cases[plans[0] % len(cases)], stop)
            plans[0] += 1

    thread = threading.Thread(target=plan_over_and_over, name="planner", daemon=True)
    thread.start()
    try:
        return timed(), plans
    finally:
        stop.set()
        thread.join(timeout=60)


def step_beside_planner(dmap, planner: JointPathPlanner, cases, progress, steps: int = 600) -> dict:
    """The shield's step, paced at the loop's period: alone, beside the planner on a thread of
    this process, and beside the planner in its own process (what `run` uses)."""
    shield = so101_shield(dmap.shield)
    q0, goal, est = cases[0]
    target = q0 + np.clip(goal - q0, -0.04, 0.04)  # a step toward the goal, into the hazard
    period = dmap.period

    def paced(label: str) -> list[float]:
        shield.reset(q0, [est.ellipsoid])
        out = []
        start = time.perf_counter()
        for k in range(steps):
            wait = start + k * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            t0 = time.perf_counter()
            shield.filter_joint_target(q0, target, [HazardInput(est.ellipsoid, est.velocity, est.radius)])
            out.append((time.perf_counter() - t0) * 1e3)
            if (k + 1) % 50 == 0:
                progress(k + 1, steps, label)
        return out

    def beside(label: str, plan_one) -> tuple[list[float], list[int]]:
        return _beside(lambda: paced(label), plan_one, cases)

    alone = paced("step alone")
    in_thread, thread_plans = beside(
        "step beside a planner thread", lambda a, b, e, stop: planner.plan(a, b, e, cancelled=stop.is_set)
    )
    kin = shield.kin
    roomy = replace(dmap.planner, budget_s=30.0)  # every plan runs to its check budget, as inline
    proc = PlanProcess(dmap.shield, roomy, kin.lower, kin.upper, dmap.recovery.speed)
    try:
        proc.submit(*cases[0])  # started and warm before the timing
        proc.poll(timeout=300)

        def in_process(a, b, e, stop) -> None:
            proc.submit(a, b, e)
            while proc.poll(timeout=0.1) is None and proc.busy:
                if stop.is_set():
                    proc.cancel()
                    return

        in_proc, proc_plans = beside("step beside the planner process", in_process)
    finally:
        proc.close()

    def pct(xs: list[float], q: float) -> float:
        return float(np.percentile(xs, q))

    return {
        "what": "the barrier program with six guards, paced at the loop's period",
        "steps": steps,
        "alone_p50_ms": pct(alone, 50),
        "alone_p99_ms": pct(alone, 99),
        "beside_p50_ms": pct(in_thread, 50),
        "beside_p99_ms": pct(in_thread, 99),
        "p99_ratio": pct(in_thread, 99) / pct(alone, 99),
        "plans_meanwhile": thread_plans[0],
        "beside_process_p50_ms": pct(in_proc, 50),
        "beside_process_p99_ms": pct(in_proc, 99),
        "process_p99_ratio": pct(in_proc, 99) / pct(alone, 99),
        "process_plans_meanwhile": proc_plans[0],
    }


def markdown(r: dict) -> str:
    ratio = (
        "-"
        if r["length_ratio_p50"] is None
        else f"{r['length_ratio_p50']:.2f} (max {r['length_ratio_max']:.2f})"
    )
    text = (
        f"Planner: {r['found']} of {r['n']} blocked scenes planned; {r['checks_p50']:.0f} validity checks "
        f"at the median; path length over the direct sweep's, median {ratio}."
    )
    loop = r.get("loop")
    if loop:
        text += (
            f"\n\nThe loop's step beside the planner ({loop['what']}; {loop['steps']} steps each): "
            f"p50/p99 {loop['alone_p50_ms']:.3f} / {loop['alone_p99_ms']:.3f} ms alone; "
            f"{loop['beside_p50_ms']:.3f} / {loop['beside_p99_ms']:.3f} ms beside a planner thread in "
            f"the same process ({loop['plans_meanwhile']} paths meanwhile; p99 ratio "
            f"{loop['p99_ratio']:.2f}); {loop['beside_process_p50_ms']:.3f} / "
            f"{loop['beside_process_p99_ms']:.3f} ms beside the planner process `run` uses "
            f"({loop['process_plans_meanwhile']} paths; p99 ratio {loop['process_p99_ratio']:.2f})."
        )
    return text
