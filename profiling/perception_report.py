"""Perception accuracy on the simulator: reset-fit center error, and flow-tracking center error
per motion condition (`edge-runtime evaluate --report perception`).

Each episode renders the external camera at reset (RGB, depth, segmentation), fits the hazard from
the oracle detector's box, then holds the arm at its start pose while the hazard follows its
commanded trajectory; every `stride` control steps a new frame is rendered and the tracker
updates. Tracking error is |estimated - true| hazard center (the fit's own offset removed, as
the anchored update intends), over every measurement.
"""

from __future__ import annotations

import numpy as np

from edge_runtime.bench.scenes import INITS_PER_SCENE, hazard_local_ellipsoid, make_episode
from edge_runtime.perception.detector import SegmentationOracleDetector, select
from edge_runtime.perception.fit import FitRefused, fit_hazard
from edge_runtime.perception.flow import FlowConfig, FlowTracker
from hardware.sim.camera import SimRGBDCamera
from hardware.sim.motion import CONDITIONS, SPEED
from hardware.sim.world import SimWorld

STEPS = 100
DT = 0.05


def hazard_geoms(world: SimWorld) -> list[int]:
    return [g for g in range(world.model.ngeom) if world.model.geom_bodyid[g] == world.hazard_body]


def _reset_view(seed: int, key: int, condition: str, speed: float = SPEED):
    """The episode's world at reset, a connected camera, its first frame and the oracle box."""
    ep = make_episode(seed, key, speed=speed)
    world = SimWorld(ep.scene.spec, ep.motion(condition))
    world.reset(ep.q_start)
    cam = SimRGBDCamera(world)
    cam.connect()
    frame = cam.read()
    oracle = SegmentationOracleDetector(cam.read_segmentation, hazard_geoms(world))
    return ep, world, cam, frame, select(oracle.detect(frame.color, "hazard"))


def track_episode(
    seed: int, key: int, condition: str, stride: int = 5, flow: FlowConfig | None = None
) -> dict:
    ep, world, cam, frame, det = _reset_view(seed, key, condition)
    try:
        if det is None:
            return {"key": key, "fit_error_mm": None, "reason": "hazard not visible at reset"}
        truth0 = (
            hazard_local_ellipsoid(world.model, world.hazard_body)
            .transformed(np.eye(3), world.hazard_position())
            .center
        )
        try:
            fit = fit_hazard([(frame, det)])
        except FitRefused as exc:
            return {"key": key, "fit_error_mm": None, "reason": str(exc)}
        fit_err = float(np.linalg.norm(fit.ellipsoid.center - truth0))
        tracker = FlowTracker(flow)
        tracker.reset(frame, fit.ellipsoid)
        errors, ms, accepted = [], [], 0
        offset = fit.ellipsoid.center - truth0
        for t in range(1, STEPS + 1):
            world.step(ep.q_start, None, DT)
            if t % stride == 0:
                r = tracker.update(cam.read())
                ms.append(r.ms)
                accepted += int(r.accepted)
                truth = (
                    hazard_local_ellipsoid(world.model, world.hazard_body)
                    .transformed(np.eye(3), world.hazard_position())
                    .center
                )
                errors.append(float(np.linalg.norm(r.center - offset - truth)))
        return {
            "key": key,
            "fit_error_mm": 1e3 * fit_err,
            "track_errors_mm": [1e3 * e for e in errors],
            "update_ms": ms,
            "accepted": accepted,
            "points": fit.n_points,
        }
    finally:
        cam.disconnect()
        world.close()


def rendered_sequence(seed: int, key: int, condition: str, count: int, stride: int = 5, speed: float = SPEED):
    """Frames at the flow cadence (arm held at its start pose) and the reset fit."""
    ep, world, cam, frame, det = _reset_view(seed, key, condition, speed)
    frames = [frame]
    fit = fit_hazard([(frame, det)]).ellipsoid
    for _ in range(count):
        world.step(ep.q_start, None, stride * DT)
        frames.append(cam.read())
    cam.disconnect()
    world.close()
    return frames, fit


def _track(args: tuple[int, int, str, int]) -> dict:
    return track_episode(*args)


def report(seed: int, episodes: int, conditions: list[str], stride: int = 5, workers: int = 1) -> dict:
    """Scenes are the episode keys 0..episodes-1; stationary runs give the fit error."""
    from multiprocessing import Pool

    keys = list(range(episodes))
    conds = ["stationary", *[c for c in conditions if c != "stationary"]]
    tasks = [(seed, k, c, stride) for c in conds for k in keys]
    with Pool(workers) as pool:
        runs = pool.map(_track, tasks)
    by_cond = {c: runs[i * len(keys) : (i + 1) * len(keys)] for i, c in enumerate(conds)}
    out = {}
    static = by_cond["stationary"]
    fit_errors = [r["fit_error_mm"] for r in static if r["fit_error_mm"] is not None]
    refused = [r["reason"] for r in static if r["fit_error_mm"] is None]
    result = {
        "episodes": episodes,
        "stride": stride,
        "fit_center_error_median_mm": float(np.median(fit_errors)) if fit_errors else None,
        "fit_center_error_p90_mm": float(np.percentile(fit_errors, 90)) if fit_errors else None,
        "fits_refused": refused,
        "conditions": out,
    }
    for cond in conditions:
        runs = by_cond[cond]
        errs = [e for r in runs if r.get("track_errors_mm") for e in r["track_errors_mm"]]
        ms = [m for r in runs if r.get("update_ms") for m in r["update_ms"]]
        out[cond] = {
            "track_center_error_median_mm": float(np.median(errs)) if errs else None,
            "track_center_error_p90_mm": float(np.percentile(errs, 90)) if errs else None,
            "measurements": len(errs),
            "update_p50_ms": float(np.percentile(ms, 50)) if ms else None,
        }
    return result


def markdown(rep: dict) -> str:
    lines = [
        f"Reset fit (oracle boxes, external camera), {rep['episodes']} static episodes "
        f"({max(1, rep['episodes'] // INITS_PER_SCENE)} scenes): median center error "
        f"{rep['fit_center_error_median_mm']:.1f} mm, p90 {rep['fit_center_error_p90_mm']:.1f} mm"
        f" ({len(rep['fits_refused'])} refused).",
        "",
        f"| condition | tracking error median (mm) | p90 (mm) | measurements (stride {rep['stride']}) |",
        "|---|---:|---:|---:|",
    ]
    for cond, r in rep["conditions"].items():
        lines.append(
            f"| {cond} | {r['track_center_error_median_mm']:.1f} | {r['track_center_error_p90_mm']:.1f} "
            f"| {r['measurements']} |"
        )
    return "\n".join(lines)


__all__ = ["CONDITIONS", "markdown", "report", "track_episode"]
