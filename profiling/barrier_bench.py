"""Barrier-step benchmark: the runtime shield against the paper's CVXPY+OSQP formulation.

Every sample is a random reachable SO-101 state (joints within 80 % of their range, every
guard above the table plane) with a random hazard ellipsoid placed a few millimetres to
centimetres from one guard, and a nominal joint velocity that drives that guard toward it,
so that many rows are active. For each sample all implementations start from the same z
and solve the same QP; the timed span is the whole barrier step (kinematics, coefficients,
solve) for every implementation.

Two timings of the runtime's step: back to back (each call right after the last, caches warm),
and paced (a 50 ms sleep before each call, as the 20 Hz loop leaves between steps: what a step
costs once the cache holds other work's data). The loop's own figure is `edge-runtime run
--summary-json`'s barrier p50/p99.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge_runtime.robots import so101_shield
from edge_runtime.shield import Ellipsoid, Shield, ShieldConfig
from edge_runtime.shield.barrier import max_separation


@dataclass
class BarrierSample:
    q: np.ndarray
    u_nom: np.ndarray
    hazard: Ellipsoid


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def sample_states(shield: Shield, n: int, seed: int) -> list[BarrierSample]:
    """Random states with a hazard near the arm (all rows initially safe)."""
    rng = np.random.default_rng(seed)
    kin = shield.kin
    mid, half = (kin.lower + kin.upper) / 2, (kin.upper - kin.lower) / 2
    limit = shield.config.command_limit or 3.0
    out: list[BarrierSample] = []
    while len(out) < n:
        q = mid + 0.8 * half * rng.uniform(-1, 1, size=kin.n)
        guards = shield.guard_poses(q)
        if min(g.center[2] for g in guards) < 0.03:
            continue
        k = int(rng.integers(len(guards)))
        g = guards[k]
        d = rng.normal(size=3)
        d[2] = abs(d[2])
        d /= np.linalg.norm(d)
        hz_rot = random_rotation(rng)
        hz_axes = rng.uniform(0.015, 0.05, size=3)
        hz_inv = (hz_rot / hz_axes) @ hz_rot.T
        reach = 1.0 / np.linalg.norm(g.inverse_shape_matrix @ d) + 1.0 / np.linalg.norm(hz_inv @ d)
        hazard = Ellipsoid(g.center + d * (reach + rng.uniform(0.002, 0.02)), hz_rot, hz_axes)
        if any(
            max_separation(e.center, e.shape_matrix, hazard.center, hazard.shape_matrix)[0] <= 0.0
            for e in guards
        ):
            continue
        j_lin = shield.guard_kinematics(q)[2][k, :3]
        speed = rng.uniform(0.1, 0.5)
        u = np.linalg.pinv(j_lin) @ (speed * d) + rng.normal(scale=0.1, size=kin.n)
        out.append(BarrierSample(q, np.clip(u, -limit, limit), hazard))
    return out


def _percentiles(ms: list[float]) -> tuple[float, float]:
    arr = np.asarray(ms)
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def run(
    n: int = 2000,
    seed: int = 0,
    warmup: int = 50,
    progress: Callable[[int, int, str], None] | None = None,
    paced_n: int = 300,
    pace_s: float = 0.05,
) -> dict:
    from .cvxpy_reference import CvxpyBarrierQP

    config = ShieldConfig(command_limit=3.0, solver="daqp")
    ours = so101_shield(config)
    numpy_path = so101_shield(ShieldConfig(command_limit=3.0, solver="daqp", step="numpy"))
    osqp = so101_shield(ShieldConfig(command_limit=3.0, solver="osqp"))
    ref_shield = so101_shield(ShieldConfig(command_limit=3.0, solver="daqp", step="numpy"))
    reference = CvxpyBarrierQP(ref_shield.program)
    samples = sample_states(ours, n + warmup, seed)

    # Same start z for every implementation; each runs its own pass over all samples
    # (isolated warm calls), so no implementation evicts another's caches mid-measurement.
    z_start = []
    for s in samples:
        ours.reset(s.q, [s.hazard])
        z_start.append(ours.z.copy())

    def timed_pass(step: Callable[[BarrierSample], np.ndarray], shield: Shield, label: str, pace: float = 0):
        times, commands = [], []
        chosen = samples if pace == 0.0 else samples[: warmup + paced_n]
        for i, (s, z0) in enumerate(zip(chosen, z_start, strict=False)):
            shield.set_z(z0)
            if pace:
                time.sleep(pace)
            t0 = time.perf_counter()
            u = step(s)
            dt_ms = (time.perf_counter() - t0) * 1e3
            if i >= warmup:
                times.append(dt_ms)
                commands.append(u)
            if progress is not None:
                progress(i + 1, len(chosen), label)
        return times, np.array(commands)

    results = []

    def step_ours(s: BarrierSample) -> np.ndarray:
        r = ours.filter(s.q, s.u_nom, [s.hazard])
        results.append(r)
        return r.command

    def step_osqp(s: BarrierSample) -> np.ndarray:
        return osqp.filter(s.q, s.u_nom, [s.hazard]).command

    def step_numpy(s: BarrierSample) -> np.ndarray:
        return numpy_path.filter(s.q, s.u_nom, [s.hazard]).command

    statuses: dict[str, int] = {}

    def step_ref(s: BarrierSample) -> np.ndarray:
        ref_shield.assemble(s.q, s.u_nom, [s.hazard])
        u, status, _ = reference.solve(ref_shield.program)
        statuses[status] = statuses.get(status, 0) + 1
        return u

    t_ours, u_ours = timed_pass(step_ours, ours, "runtime (compiled)")
    results = results[warmup:]
    t_numpy, u_numpy = timed_pass(step_numpy, numpy_path, "runtime (numpy)")
    t_osqp, u_osqp = timed_pass(step_osqp, osqp, "runtime (OSQP)")
    t_ref, u_ref = timed_pass(step_ref, ref_shield, "reference (CVXPY)")
    paced: dict = {"pace_ms": 1e3 * pace_s}
    if paced_n > 0:
        times, _ = timed_pass(step_ours, ours, "paced (compiled)", pace_s)
        paced.update(zip(("p50_ms", "p99_ms"), _percentiles(times), strict=True), n=len(times))
        times, _ = timed_pass(step_numpy, numpy_path, "paced (numpy)", pace_s)
        paced["numpy"] = dict(zip(("p50_ms", "p99_ms"), _percentiles(times), strict=True))
    d_ours = np.max(np.abs(u_ours - u_ref), axis=1)
    d_numpy = np.max(np.abs(u_numpy - u_ref), axis=1)
    d_osqp = np.max(np.abs(u_osqp - u_ref), axis=1)
    active = [int(r.active.sum()) for r in results]
    corrected = [r.corrected for r in results]

    p50, p99 = _percentiles(t_ours)
    r50, r99 = _percentiles(t_ref)
    o50, o99 = _percentiles(t_osqp)
    n50, n99 = _percentiles(t_numpy)
    act = np.asarray(active)
    return {
        "workload": "barrier",
        "device": "CPU",
        "implementation": "DAQP (dual active set), compiled step (numba)",
        "guards": list(ours.row_names),
        "n": len(t_ours),
        "seed": seed,
        "p50_ms": p50,
        "p99_ms": p99,
        "reference": {
            "name": "CVXPY Parameter problem + OSQP (paper formulation, built once)",
            "settings": reference.settings,
            "p50_ms": r50,
            "p99_ms": r99,
            "statuses": statuses,
        },
        "speedup_p50": r50 / p50,
        "speedup_p99": r99 / p99,
        "max_abs_diff": float(d_ours.max()),
        "paced": paced,
        "variants": {
            "numpy-step": {"p50_ms": n50, "p99_ms": n99, "max_abs_diff": float(d_numpy.max())},
            "osqp-workspace": {"p50_ms": o50, "p99_ms": o99, "max_abs_diff": float(d_osqp.max())},
        },
        "active_rows_mean": float(act.mean()),
        "steps_with_active_row": float(np.mean(act > 0)),
        "steps_corrected": float(np.mean(corrected)),
        "samples_ms": list(map(float, t_ours)),
    }


def markdown(result: dict) -> str:
    ref = result["reference"]
    osqp = result["variants"]["osqp-workspace"]
    nump = result["variants"]["numpy-step"]
    paced = result.get("paced", {})
    lines = [
        f"Barrier step, {len(result['guards'])} guarded ellipsoids, n = {result['n']} states "
        f"(seed {result['seed']}); {100 * result['steps_with_active_row']:.0f}% of steps with an "
        f"active row, {result['active_rows_mean']:.2f} active rows on average.",
        "",
        "| implementation | p50 (ms) | p99 (ms) | max abs diff vs reference |",
        "|---|---:|---:|---:|",
        f"| runtime: compiled step + DAQP | {result['p50_ms']:.3f} | {result['p99_ms']:.3f} "
        f"| {result['max_abs_diff']:.2e} |",
        f"| runtime: numpy step + DAQP (the reference path) | {nump['p50_ms']:.3f} | {nump['p99_ms']:.3f} "
        f"| {nump['max_abs_diff']:.2e} |",
        f"| runtime: persistent OSQP workspace | {osqp['p50_ms']:.3f} | {osqp['p99_ms']:.3f} "
        f"| {osqp['max_abs_diff']:.2e} |",
        f"| reference: {ref['name']} | {ref['p50_ms']:.3f} | {ref['p99_ms']:.3f} | - |",
        "",
        f"Speedup of the runtime (compiled step) over the reference: {result['speedup_p50']:.1f}x at p50, "
        f"{result['speedup_p99']:.1f}x at p99.",
    ]
    if "p50_ms" in paced:
        p = paced["numpy"]
        lines += [
            "",
            f"Paced ({paced['pace_ms']:.0f} ms sleep before each call, n = {paced['n']}): compiled "
            f"{paced['p50_ms']:.3f} / {paced['p99_ms']:.3f} ms, "
            f"numpy {p['p50_ms']:.3f} / {p['p99_ms']:.3f} ms "
            "(p50 / p99). Back to back, the same steps: the table above.",
        ]
    return "\n".join(lines)
