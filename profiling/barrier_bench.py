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


def _timed_pass(
    samples: list[BarrierSample],
    z_start: list[np.ndarray],
    warmup: int,
    step: Callable[[BarrierSample], np.ndarray],
    shield: Shield,
    label: str,
    progress: Callable[[int, int, str], None] | None,
    pace: float = 0.0,
) -> tuple[list[float], np.ndarray]:
    """One implementation over the samples, each from the same start z: its times after the warmup
    (sleeping `pace` s before each call: the 20 Hz loop's idle gap) and its commands."""
    times, commands = [], []
    for i, (s, z0) in enumerate(zip(samples, z_start, strict=False)):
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
            progress(i + 1, len(samples), label)
    return times, np.array(commands)


def _p50_p99(ms: list[float]) -> dict:
    return dict(zip(("p50_ms", "p99_ms"), _percentiles(ms), strict=True))


def _implementations():
    """The runtime's step (compiled), its numpy twin, the OSQP workspace, and the CVXPY reference
    on a shield of its own."""
    from .cvxpy_reference import CvxpyBarrierQP

    ours = so101_shield(ShieldConfig(command_limit=3.0, solver="daqp"))
    numpy_path = so101_shield(ShieldConfig(command_limit=3.0, solver="daqp", step="numpy"))
    osqp = so101_shield(ShieldConfig(command_limit=3.0, solver="osqp"))
    ref_shield = so101_shield(ShieldConfig(command_limit=3.0, solver="daqp", step="numpy"))
    return ours, numpy_path, osqp, ref_shield, CvxpyBarrierQP(ref_shield.program)


def _start_planes(shield: Shield, samples: list[BarrierSample]) -> list[np.ndarray]:
    """Same start z for every implementation; each runs its own pass over all samples (isolated
    warm calls), so no implementation evicts another's caches mid-measurement."""
    z_start = []
    for s in samples:
        shield.reset(s.q, [s.hazard])
        z_start.append(shield.z.copy())
    return z_start


def run(
    n: int = 2000,
    seed: int = 0,
    warmup: int = 50,
    progress: Callable[[int, int, str], None] | None = None,
    paced_n: int = 300,
    pace_s: float = 0.05,
) -> dict:
    ours, numpy_path, osqp, ref_shield, reference = _implementations()
    samples = sample_states(ours, n + warmup, seed)
    z_start = _start_planes(ours, samples)
    results = []

    def step_ours(s: BarrierSample) -> np.ndarray:
        r = ours.filter(s.q, s.u_nom, [s.hazard])
        results.append(r)
        return r.command

    statuses: dict[str, int] = {}

    def step_ref(s: BarrierSample) -> np.ndarray:
        ref_shield.assemble(s.q, s.u_nom, [s.hazard])
        u, status, _ = reference.solve(ref_shield.program)
        statuses[status] = statuses.get(status, 0) + 1
        return u

    def timed(step, shield, label, pace=0.0):
        chosen = samples if pace == 0.0 else samples[: warmup + paced_n]
        return _timed_pass(chosen, z_start, warmup, step, shield, label, progress, pace)

    t_ours, u_ours = timed(step_ours, ours, "runtime (compiled)")
    results = results[warmup:]
    t_numpy, u_numpy = timed(
        lambda s: numpy_path.filter(s.q, s.u_nom, [s.hazard]).command, numpy_path, "runtime (numpy)"
    )
    t_osqp, u_osqp = timed(lambda s: osqp.filter(s.q, s.u_nom, [s.hazard]).command, osqp, "runtime (OSQP)")
    t_ref, u_ref = timed(step_ref, ref_shield, "reference (CVXPY)")
    paced: dict = {"pace_ms": 1e3 * pace_s}
    if paced_n > 0:
        times, _ = timed(step_ours, ours, "paced (compiled)", pace_s)
        paced.update(_p50_p99(times), n=len(times))
        times, _ = timed(
            lambda s: numpy_path.filter(s.q, s.u_nom, [s.hazard]).command, numpy_path, "paced (numpy)", pace_s
        )
        paced["numpy"] = _p50_p99(times)
    act = np.asarray([int(r.active.sum()) for r in results])
    p50, p99 = _percentiles(t_ours)
    r50, r99 = _percentiles(t_ref)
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
        "max_abs_diff": float(np.max(np.abs(u_ours - u_ref))),
        "paced": paced,
        "variants": {
            "numpy-step": {**_p50_p99(t_numpy), "max_abs_diff": float(np.max(np.abs(u_numpy - u_ref)))},
            "osqp-workspace": {**_p50_p99(t_osqp), "max_abs_diff": float(np.max(np.abs(u_osqp - u_ref)))},
        },
        "active_rows_mean": float(act.mean()),
        "steps_with_active_row": float(np.mean(act > 0)),
        "steps_corrected": float(np.mean([r.corrected for r in results])),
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
