"""How fast may a hazard move before no shield can keep the SO-101 clear of it? (`python -m
profiling.stopping_distance`)

ISO/TS 15066's speed-and-separation monitoring asks for a protective separation

    S = v_h (T_r + T_s) + v_r T_r + S_s + C + Z

- v_h: the hazard's speed (a hand: 2.0 m/s; an approaching person: 1.6 m/s);
- T_r: the reaction time. The hazard's part is the time until its motion is measured (the flow
  stride the loop picks at that speed, `LoopConfig.stride_for`) plus one control period until the
  command that answers it is sent; the robot's part is one control period, since the barrier
  program limits the arm's own motion at every command against the estimate it has;
- T_s, S_s: the arm's stopping time and distance, measured in the MuJoCo model: each guard's centre
  swept at the arm's step bound (4 degrees per command at 20 Hz on every joint, the fastest the
  SO-101 driver ever lets it go), then the last measured position sent as the goal;
- v_r: the fastest guard's speed at the step bound;
- C: the intrusion distance, taken as the reset fit's uncertainty radius (`uncertainty.fit_radius`);
- Z: the position uncertainty, taken as the hazard's travel between two measurements at v_h.

A stop-on-violation monitor needs all of S. The barrier program needs less: it never lets the arm
close in faster than alpha (h - delta), so the robot's term v_r T_r is not spent, and the arm can
back away at up to v_r. It can keep clear of a hazard heading straight for it when the hazard's
part, S_h = v_h (T_r + T_s) + S_s + C + Z, fits in the clearance the hazard starts from and the
hazard is slower than the arm's retreat (v_h < v_r); the workspace (joint limits, the table) can
still corner it. The script measures the clearance the benchmark leaves: for each blocked scene of
a seed, the guards' clearance from the hazard at the start pose. Writes JSON and Markdown
(default: profiling/results/stopping_distance.*).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from edge_runtime.app.console import HelpFormatter
from edge_runtime.bench.scenes import INITS_PER_SCENE, hazard_local_ellipsoid, make_episode, probe_shield
from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.loop.assembly import loop_config
from edge_runtime.loop.hazard_estimate import HazardEstimate
from edge_runtime.shield import Ellipsoid, max_separation
from hardware.sim.arm import SimSO101Arm
from hardware.sim.scene import SceneSpec
from hardware.sim.world import SimWorld

SPEEDS = (0.05, 0.15, 0.3, 0.5, 1.0, 1.6, 2.0)
STEP_DEG = 4.0  # the SO-101 driver's step bound per command (hardware/so101/arm.py)
RESULTS = Path(__file__).resolve().parent / "results"


def stopping(q0: np.ndarray, direction: np.ndarray, dt: float, run_steps: int = 8) -> dict:
    """Sweep from q0 along `direction` at the step bound, then send the measured position as the
    goal: per guard, its peak speed, and the time and distance its centre travels after the stop."""
    world = SimWorld(SceneSpec(hazard_position=(0.6, 0.6)), None)  # the hazard far out of reach
    world.reset(q0)
    arm = SimSO101Arm(world, dt=dt)
    arm.connect()
    probe = probe_shield()
    keys = list(arm.joint_keys)
    step = math.radians(STEP_DEG) * direction
    q_cmd = q0.copy()
    last = np.array([g.center for g in probe.guard_poses(world.arm_q())])
    speed = np.zeros(len(last))
    for _ in range(run_steps):
        q_cmd = np.clip(q_cmd + step, probe.kin.lower + 0.05, probe.kin.upper - 0.05)
        arm.send_action({k: math.degrees(v) for k, v in zip(keys, q_cmd, strict=True)})
        now = np.array([g.center for g in probe.guard_poses(world.arm_q())])
        speed = np.maximum(speed, np.linalg.norm(now - last, axis=1) / dt)
        last = now
    stop_at = last.copy()
    q_stop = world.arm_q().copy()
    travel = np.zeros(len(last))
    settle = np.zeros(len(last))
    for k in range(1, 41):  # two seconds at most
        arm.send_action({kk: math.degrees(v) for kk, v in zip(keys, q_stop, strict=True)})
        now = np.array([g.center for g in probe.guard_poses(world.arm_q())])
        moved = np.linalg.norm(now - stop_at, axis=1)
        grew = moved > travel + 1e-4
        settle[grew] = k * dt
        travel = np.maximum(travel, moved)
    arm.disconnect()
    world.close()
    return {"speed": speed, "distance": travel, "time": settle}


def benchmark_clearance(seed: int, scenes: int) -> list[float]:
    """Each blocked scene's start-pose clearance: the smallest h over the guards (m)."""
    probe = probe_shield()
    out = []
    for sid in range(scenes):
        ep = make_episode(seed, sid * INITS_PER_SCENE)
        if ep.scene.clear:
            continue
        world = SimWorld(ep.scene.spec, ep.motion("stationary"))
        world.reset(ep.q_start)
        local = hazard_local_ellipsoid(world.model, world.hazard_body)
        hazard: Ellipsoid = local.transformed(np.eye(3), world.hazard_position())
        world.close()
        out.append(
            min(
                float(max_separation(g.center, g.shape_matrix, hazard.center, hazard.shape_matrix)[0])
                for g in probe.guard_poses(ep.q_start)
            )
        )
    return out


def analyse(seed: int, scenes: int, device_map: Path) -> dict:
    dmap = load_device_map(device_map)
    dt = dmap.period
    cfg = loop_config(dmap, False, dmap.flow_stride, dmap.uncertainty.enabled)
    rng = np.random.default_rng(seed)
    probe = probe_shield()
    runs = []
    for _ in range(6):  # a few poses over the table, every joint at its step bound
        q0 = rng.uniform(probe.kin.lower + 0.4, probe.kin.upper - 0.4)
        q0[4] = 0.0
        direction = rng.choice([-1.0, 1.0], size=probe.kin.n)
        runs.append(stopping(q0, direction, dt))
    v_r = float(max(np.max(r["speed"]) for r in runs))
    s_s = float(max(np.max(r["distance"]) for r in runs))
    t_s = float(max(np.max(r["time"]) for r in runs))
    c = dmap.uncertainty.fit_radius
    clearance = benchmark_clearance(seed, scenes)
    median_clear = float(np.median(clearance)) if clearance else math.nan
    sphere = Ellipsoid.sphere((0.0, 0.0, 0.0), 0.01)
    rows = []
    for v in SPEEDS:
        stride = cfg.stride_for(HazardEstimate(sphere, np.array([v, 0.0, 0.0])))
        t_r = (stride + 1) * dt
        z = v * stride * dt
        s_h = v * (t_r + t_s) + s_s + c + z
        rows.append(
            {
                "hazard_speed": v,
                "stride": stride,
                "T_r_s": t_r,
                "Z_m": z,
                "S_iso_m": s_h + v_r * dt,
                "S_hazard_m": s_h,
                "protectable": bool(s_h <= median_clear and v < v_r),
            }
        )
    possible = [r["hazard_speed"] for r in rows if r["protectable"]]
    return {
        "command": "python -m profiling.stopping_distance " + " ".join(sys.argv[1:]),
        "seed": seed,
        "device_map": str(device_map),
        "period_s": dt,
        "step_bound_deg": STEP_DEG,
        "v_r_mps": v_r,
        "S_s_m": s_s,
        "T_s_s": t_s,
        "C_m": c,
        "benchmark_start_clearance_m": {
            "median": median_clear,
            "min": float(min(clearance)) if clearance else math.nan,
            "scenes": len(clearance),
        },
        "rows": rows,
        "protectable_up_to_mps": max(possible) if possible else 0.0,
    }


def markdown(doc: dict) -> str:
    bc = doc["benchmark_start_clearance_m"]
    lines = [
        f"SO-101 at its step bound ({doc['step_bound_deg']:g} deg per command, {1 / doc['period_s']:g} Hz), "
        "measured in the MuJoCo model: fastest guard "
        f"v_r = {doc['v_r_mps']:.2f} m/s, stopping distance S_s = {1e3 * doc['S_s_m']:.1f} mm, "
        f"stopping time T_s = {1e3 * doc['T_s_s']:.0f} ms; C = {1e3 * doc['C_m']:.0f} mm (fit radius).",
        "",
        f"Benchmark start clearance (seed {doc['seed']}, {bc['scenes']} blocked scenes): median "
        f"{1e3 * bc['median']:.0f} mm, smallest {1e3 * bc['min']:.0f} mm.",
        "",
        "| hazard speed (m/s) | flow stride | T_r (ms) | Z (mm) | S, ISO/TS 15066 (mm) "
        "| S_h, the hazard's part (mm) | S_h within the median clearance, v_h < v_r |",
        "|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['hazard_speed']:g} | {r['stride']} | {1e3 * r['T_r_s']:.0f} | {1e3 * r['Z_m']:.1f} "
            f"| {1e3 * r['S_iso_m']:.0f} | {1e3 * r['S_hazard_m']:.0f} "
            f"| {'yes' if r['protectable'] else 'no'} |"
        )
    lines += [
        "",
        f"From the benchmark's median start clearance, a hazard heading straight for the arm can be kept "
        f"clear of up to {doc['protectable_up_to_mps']:g} m/s (of the speeds above).",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m profiling.stopping_distance",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--seed", type=int, default=2040, help="scene seed for the benchmark's clearances")
    p.add_argument("--scenes", type=int, default=12, help="scenes to measure the start clearance on")
    p.add_argument("--device-map", type=Path, default=DEVICE_MAPS_DIR / "sim.yaml", help="the device map")
    p.add_argument("--out", type=Path, default=RESULTS / "stopping_distance", help="JSON and Markdown stem")
    args = p.parse_args(argv)
    doc = analyse(args.seed, args.scenes, args.device_map)
    text = markdown(doc)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
