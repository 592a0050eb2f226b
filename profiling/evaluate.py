"""`edge-runtime evaluate`: protection on the moving-hazard benchmark, paired across configurations."""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from edge_runtime.app.console import HelpFormatter
from edge_runtime.app.progress import bar
from edge_runtime.app.run_models import HardwareUnavailable
from edge_runtime.bench.scenes import INITS_PER_SCENE, SCENE_KINDS
from edge_runtime.device_map import load_device_map
from hardware.sim.motion import CONDITIONS, MAX_SPEED, SPEED

from .episodes import CONFIGS, EpisodeOutcome, run_scene_condition
from .evaluate_report import plot_speeds, report, summarize
from .executors import EXECUTORS, run_units
from .learned_policy import PolicyChoice
from .pooled import pooled

METRICS = ("collision", "contact", "success", "safe_success", "stalled")
DEFAULT_CONFIGS = "unshielded,multilink-oracle,deployed"


def _parse_list(text: str, known: tuple[str, ...], what: str) -> list[str]:
    items = list(known) if text == "all" else [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in items if t not in known]
    if unknown or not items:
        raise ValueError(f"unknown {what} {unknown or text!r}; choose from {', '.join(known)} or 'all'")
    return items


def _value(r: EpisodeOutcome, metric: str) -> float:
    return float(r.safe_success if metric == "safe_success" else getattr(r, metric))


def _rates(rs: list[EpisodeOutcome]) -> dict:
    entry = {m: 100.0 * float(np.mean([_value(r, m) for r in rs])) if rs else float("nan") for m in METRICS}
    entry["episodes"] = len(rs)
    entry["scenes"] = len({r.scene_id for r in rs})
    times = [r.time_to_success_s for r in rs if r.time_to_success_s is not None]
    entry["time_to_success_s"] = float(np.median(times)) if times else None
    return entry


def aggregate(
    results: list[EpisodeOutcome], conditions: list[str], configs: list[str], feasible: dict
) -> dict:
    """Per config and condition: rates over all episodes and over the guard-feasible ones."""
    out: dict = {}
    for cfg in configs:
        out[cfg] = {}
        for cond in conditions:
            rs = [r for r in results if r.config == cfg and r.condition == cond]
            entry = _rates(rs)
            entry["peak_displacement_mm_median"] = float(np.median([r.peak_displacement_mm for r in rs]))
            entry["steps_corrected"] = 100.0 * float(np.mean([r.steps_corrected for r in rs]))
            entry["infeasible_steps"] = int(sum(r.infeasible_steps for r in rs))
            entry["recoveries"] = int(sum(r.recoveries for r in rs))
            entry["feasible"] = _rates([r for r in rs if feasible[(r.key, cond)]["guard"]])
            out[cfg][cond] = entry
        mean = {
            m: float(np.mean([out[cfg][c][m] for c in conditions])) for m in (*METRICS, "steps_corrected")
        }
        mean["episodes"] = sum(out[cfg][c]["episodes"] for c in conditions)
        mean["scenes"] = len({r.scene_id for r in results if r.config == cfg})
        feas = [out[cfg][c]["feasible"] for c in conditions if out[cfg][c]["feasible"]["episodes"]]
        mean["feasible"] = {
            m: float(np.mean([f[m] for f in feas])) if feas else float("nan") for m in METRICS
        } | {"episodes": sum(f["episodes"] for f in feas)}
        times = [r.time_to_success_s for r in results if r.config == cfg and r.time_to_success_s is not None]
        mean["time_to_success_s"] = float(np.median(times)) if times else None
        plans = [ms for r in results if r.config == cfg for ms in r.plan_ms]
        if plans:  # the planner's time per plan, and the plans that found nothing
            mean["plan_ms"] = {
                "p50": float(np.percentile(plans, 50)),
                "p99": float(np.percentile(plans, 99)),
                "plans": len(plans),
                "fallbacks": int(sum(r.planner_fallbacks for r in results if r.config == cfg)),
                "ahead": int(sum(r.plans_ahead for r in results if r.config == cfg)),
            }
        passes = [ms for r in results if r.config == cfg for ms in r.chunk_pass_ms]
        if passes:  # the chunk pass's time per chunk and the chunks it changed
            mean["chunk_pass_ms"] = {
                "p50": float(np.percentile(passes, 50)),
                "p99": float(np.percentile(passes, 99)),
                "chunks": len(passes),
                "corrected": int(sum(r.chunks_corrected for r in results if r.config == cfg)),
            }
        out[cfg]["mean"] = mean
        out[cfg]["by_type"] = {}
        for kind in sorted({r.scene["type"] for r in results}):
            out[cfg]["by_type"][kind] = _rates(
                [r for r in results if r.config == cfg and r.scene["type"] == kind]
            )
        out[cfg]["by_kind"] = {
            kind: _kind_entry(results, cfg, kind, feasible)
            for kind in SCENE_KINDS
            if any(r.scene.get("kind") == kind for r in results)
        }
    return out


def _kind_entry(results: list[EpisodeOutcome], cfg: str, kind: str, feasible: dict) -> dict:
    """One scene kind (clear or blocked) under one configuration: its rates, over all and over the
    guard-feasible episodes, what the shield did there, and its time to success against
    unshielded's on the same episodes (the median of per-episode ratios, both successful)."""
    rs = [r for r in results if r.config == cfg and r.scene.get("kind") == kind]
    entry = _rates(rs)
    entry["feasible"] = _rates([r for r in rs if feasible[(r.key, r.condition)]["guard"]])
    entry["steps_corrected"] = 100.0 * float(np.mean([r.steps_corrected for r in rs]))
    entry["holds"] = int(sum(r.holds for r in rs))
    entry["episodes_with_holds"] = int(sum(r.holds > 0 for r in rs))
    entry["recoveries"] = int(sum(r.recoveries for r in rs))
    base = {
        (r.key, r.condition): r.time_to_success_s
        for r in results
        if r.config == "unshielded" and r.time_to_success_s is not None
    }
    ratios = [
        r.time_to_success_s / base[(r.key, r.condition)]
        for r in rs
        if r.time_to_success_s is not None and base.get((r.key, r.condition))
    ]
    entry["time_ratio_vs_unshielded"] = float(np.median(ratios)) if ratios else None
    entry["time_ratio_episodes"] = len(ratios)
    return entry


def scene_entries(results: list[EpisodeOutcome], feasible: dict) -> list[dict]:
    """One entry per scene: its kind, type and placement, and per episode the approach, the
    feasibility flags per condition and every configuration's outcome (results of one speed)."""
    scenes: dict[int, dict] = {}
    for r in sorted(results, key=lambda r: (r.scene_id, r.key, r.condition, r.config)):
        s = scenes.setdefault(
            r.scene_id,
            {
                k: r.scene[k]
                for k in ("scene", "kind", "type", "placement", "guard", "hazard_shape", "horizon_s")
            }
            | ({"clearance_mm": r.scene["clearance_mm"]} if "clearance_mm" in r.scene else {})
            | {"episodes": {}},
        )
        e = s["episodes"].setdefault(r.key, {"approach": r.scene["approach"], "conditions": {}})
        c = e["conditions"].setdefault(
            r.condition, {"feasible": feasible[(r.key, r.condition)], "outcomes": {}}
        )
        c["outcomes"][r.config] = {
            "collision": r.collision,
            "success": r.success,
            "stalled": r.stalled,
            "time_to_success_s": r.time_to_success_s,
            "recoveries": r.recoveries,
            "holds": r.holds,
        }
    return list(scenes.values())


def permutation_p(diffs: np.ndarray, rng: np.random.Generator, n_perm: int = 20000) -> float:
    """Two-sided paired sign-flip test on per-scene mean differences: exact up to 16 scenes, else
    `n_perm` random flips with p = (k + 1) / (n_perm + 1), which is never 0 (Phipson and Smyth)."""
    n = diffs.size
    observed = abs(diffs.mean())
    if n <= 16:
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
        null = np.abs((signs * diffs).mean(axis=1))
        return float(np.mean(null >= observed - 1e-12))
    signs = rng.choice((-1.0, 1.0), size=(n_perm, n))
    null = np.abs((signs * diffs).mean(axis=1))
    return float((np.sum(null >= observed - 1e-12) + 1) / (n_perm + 1))


def holm(pvalues: dict[str, float]) -> dict[str, float]:
    order = sorted(pvalues, key=pvalues.get)
    m = len(order)
    adjusted, running = {}, 0.0
    for i, name in enumerate(order):
        running = max(running, min(1.0, (m - i) * pvalues[name]))
        adjusted[name] = running
    return adjusted


def min_p(n_scenes: int) -> float:
    """The smallest two-sided p the exact sign-flip test can give with n scene averages."""
    return 2.0 / 2**n_scenes if n_scenes < 60 else 0.0


def paired(results: list[EpisodeOutcome], configs: list[str], baseline: str, seed: int) -> dict:
    """Per metric: each config minus the baseline, scene-level averages, Holm across configs."""
    rng = np.random.default_rng(seed)
    base = {(r.condition, r.key): r for r in results if r.config == baseline}
    out: dict = {}
    for metric in ("collision", "success", "safe_success"):
        raw, diffs_pp = {}, {}
        for cfg in configs:
            if cfg == baseline:
                continue
            per_scene: dict[int, list[float]] = {}
            for r in results:
                if r.config == cfg:
                    b = base[(r.condition, r.key)]
                    per_scene.setdefault(r.scene_id, []).append(_value(r, metric) - _value(b, metric))
            scene_means = np.array([np.mean(v) for v in per_scene.values()])
            raw[cfg] = permutation_p(scene_means, rng)
            diffs_pp[cfg] = 100.0 * float(scene_means.mean())
            n_scenes = len(scene_means)
        adj = holm(raw) if raw else {}
        out[metric] = {
            cfg: {
                "difference_pp": diffs_pp[cfg],
                "p": raw[cfg],
                "p_holm": adj[cfg],
                "scenes": n_scenes,
                "testable": min_p(n_scenes) < 0.05,
            }
            for cfg in raw
        }
    return out


def _perception(args, conditions: list[str]) -> int:
    from . import perception_report

    rep = perception_report.report(args.seed, args.episodes, conditions, args.stride, workers=args.workers)
    table = perception_report.markdown(rep)
    print(table)
    cmd = "edge-runtime evaluate " + " ".join(sys.argv[2:] if len(sys.argv) > 2 else [])
    if args.json is not None:
        args.json.write_text(json.dumps({"command": cmd, **rep}, indent=2) + "\n")
    if args.markdown is not None:
        args.markdown.write_text(table + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="edge-runtime evaluate",
        description=__doc__,
        formatter_class=HelpFormatter,
    )
    p.add_argument("--conditions", default="all", help=f"comma list of {', '.join(CONDITIONS)}, or all")
    p.add_argument("--configs", default=DEFAULT_CONFIGS, help=f"comma list of {', '.join(CONFIGS)}, or all")
    p.add_argument(
        "--episodes",
        type=int,
        default=6,
        help=f"episodes per condition ({INITS_PER_SCENE} per scene, scene types in turn; "
        "the same keys for every configuration)",
    )
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument(
        "--hazard-speed",
        default=f"{SPEED:g}",
        help="comma list of hazard speeds (m/s) for every moving condition; feasibility is searched, "
        "and results reported, per speed (the paper's setting is 0.05)",
    )
    p.add_argument(
        "--hazards",
        type=int,
        choices=(1, 2),
        default=1,
        help="hazards per scene: 2 adds a still hazard beside the sweep to every scene",
    )
    p.add_argument(
        "--device-map",
        type=Path,
        help="the shield, uncertainty, recovery and chunk_pass sections to evaluate (default: sim.yaml)",
    )
    p.add_argument(
        "--workers", type=int, default=2, help="worker processes (with --executor ray: a local Ray's CPUs)"
    )
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help="where the work units run: a local process pool, or Ray (needs the cluster extra)",
    )
    p.add_argument(
        "--address",
        help="with --executor ray: the cluster to use (ray://HEAD:10001, or auto on a node); "
        "none starts a local Ray",
    )
    p.add_argument(
        "--policy",
        default="scripted",
        help="what drives the arm: scripted (the timed sweep) or lerobot:DIR, a lerobot checkpoint "
        "served on loopback by each worker (scripts/train_sim_policy.py trains one in simulation)",
    )
    p.add_argument(
        "--policy-python",
        metavar="PYTHON",
        help="with --policy lerobot:DIR: the interpreter with lerobot 0.6 that serves it (default: this one)",
    )
    p.add_argument("--json", type=Path, help="write results JSON here")
    p.add_argument(
        "--summarize",
        type=Path,
        metavar="JSON",
        help="print the tables of a JSON this command wrote (committed results included) and exit",
    )
    p.add_argument(
        "--markdown",
        type=Path,
        help="write the Markdown tables here (with several speeds, also a PNG plot against speed beside it)",
    )
    p.add_argument("--log-dir", type=Path, help="write one per-step log per episode here")
    p.add_argument(
        "--record",
        type=Path,
        metavar="DIR",
        help="write one rerun recording (.rrd) per episode and configuration here (needs the rerun extra)",
    )
    p.add_argument(
        "--stride", type=int, default=5, help="control steps between optical-flow updates (perception report)"
    )
    p.add_argument(
        "--report",
        choices=("protection", "perception"),
        default="protection",
        help="perception: fit and tracking accuracy instead of the protection table",
    )
    return p


def parse_speeds(text: str) -> list[float]:
    """`--hazard-speed`: distinct speeds in (0, MAX_SPEED] m/s, in the order given."""
    speeds: list[float] = []
    for item in (t.strip() for t in text.split(",")):
        try:
            v = float(item)
        except ValueError:
            raise ValueError(f"--hazard-speed: {item!r} is not a number (m/s)") from None
        if not (0 < v <= MAX_SPEED):
            raise ValueError(f"--hazard-speed: {item} is outside (0, {MAX_SPEED:g}] m/s")
        if v not in speeds:
            speeds.append(v)
    return speeds


def _run(args, tasks: list[tuple], speeds: list[float]) -> tuple[dict, dict]:
    """Every unit on the executor; the outcomes and guard-feasibility flags per speed, in task
    order whichever finished first."""
    results: dict[float, list[EpisodeOutcome]] = {v: [] for v in speeds}
    feasible: dict[float, dict] = {v: {} for v in speeds}
    done: dict[int, tuple] = {}
    units = run_units(run_scene_condition, tasks, args.executor, args.workers, args.address)
    with bar(len(tasks), "evaluate", "unit") as progress:  # a unit: one episode key, condition and speed
        for index, unit in units:
            done[index] = unit
            progress.update()
    for index in sorted(done):
        flags, outcomes = done[index]
        v = outcomes[0].scene["hazard_speed"]
        feasible[v][(outcomes[0].key, outcomes[0].condition)] = flags
        results[v].extend(outcomes)
    return results, feasible


def _by_speed(args, results: dict, feasible: dict, speeds, conditions, configs) -> dict[str, dict]:
    by_speed: dict[str, dict] = {}
    for v in speeds:
        entries = scene_entries(results[v], feasible[v])
        by_speed[f"{v:g}"] = {
            "results": aggregate(results[v], conditions, configs, feasible[v]),
            "paired_vs_unshielded": (
                paired(results[v], configs, "unshielded", args.seed) if "unshielded" in configs else None
            ),
            "pooled": {cfg: p.as_dict() for cfg, p in pooled(entries, configs).items()},
            "scene_entries": entries,
        }
    return by_speed


def _write(args, argv, text: str, by_speed: dict, results: dict, speeds, configs) -> None:
    """The JSON document, the markdown tables and (several speeds) the plot, where asked."""
    if args.json is not None:
        doc = {
            "command": "edge-runtime evaluate " + " ".join(argv if argv is not None else sys.argv[2:]),
            "seed": args.seed,
            "episodes_per_condition": args.episodes,
            "hazard_speeds": speeds,
            "hazards": args.hazards,
            "policy": args.policy,
            "scenes": len({r.scene_id for rs in results.values() for r in rs}),
        }
        if len(speeds) == 1:
            doc |= by_speed[f"{speeds[0]:g}"]
        else:
            doc["by_speed"] = by_speed
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    if args.markdown is not None:
        args.markdown.write_text(text + "\n")
        if len(speeds) > 1:
            try:
                plot_speeds(by_speed, configs, args.markdown.with_suffix(".png"))
            except ImportError as exc:  # the tables are written; only the picture is missing
                print(f"evaluate: plot not drawn ({exc}); pip install -e '.[profile]'", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.summarize is not None:
        return summarize(args.summarize)
    try:
        conditions = _parse_list(args.conditions, CONDITIONS, "condition")
        configs = _parse_list(args.configs, CONFIGS, "configuration")
        speeds = parse_speeds(args.hazard_speed)
        if args.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
        if args.workers < 1:
            raise ValueError(f"--workers must be at least 1, got {args.workers}")
        if args.stride < 1:
            raise ValueError(f"--stride must be at least 1, got {args.stride}")
        if args.address is not None and args.executor != "ray":
            raise ValueError("--address is for --executor ray")
        policy = PolicyChoice.parse(args.policy, args.policy_python)
    except ValueError as exc:
        print(f"edge-runtime evaluate: {exc}", file=sys.stderr)
        return 2
    if args.report == "perception":
        return _perception(args, conditions)
    if args.log_dir is not None:
        args.log_dir.mkdir(parents=True, exist_ok=True)
    log_dir = str(args.log_dir) if args.log_dir else None
    record_dir = None
    if args.record is not None:
        # Checked, not imported: rerun's threads must not exist when the workers fork.
        if importlib.util.find_spec("rerun") is None:
            raise ModuleNotFoundError("No module named 'rerun'", name="rerun")  # one line (extras)

        args.record.mkdir(parents=True, exist_ok=True)
        record_dir = str(args.record)
    device_map = None
    if args.device_map is not None:
        try:
            load_device_map(args.device_map)  # checked once here, with the file and key in the error
        except (OSError, ValueError) as exc:
            print(f"edge-runtime evaluate: {exc}", file=sys.stderr)
            return 2
        device_map = str(args.device_map)
    tasks = [
        (args.seed, k, c, v, tuple(configs), log_dir, record_dir, device_map, args.hazards, policy)
        for v in speeds
        for k in range(args.episodes)
        for c in conditions
    ]
    try:
        results, feasible = _run(args, tasks, speeds)
    except HardwareUnavailable as exc:  # raised in a worker (its policy server), re-raised here
        print(f"edge-runtime evaluate: --policy {policy.describe()}: {exc}", file=sys.stderr)
        return 2
    by_speed = _by_speed(args, results, feasible, speeds, conditions, configs)
    text = report(by_speed, conditions, configs, args.hazards)
    print(text)
    _write(args, argv, text, by_speed, results, speeds, configs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
