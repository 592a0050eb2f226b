"""`edge-runtime evaluate`: protection on the moving-hazard benchmark, paired across configurations."""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

from hardware.sim.motion import CONDITIONS

from .episodes import CONFIGS, EpisodeResult, make_episode, run_episode

METRICS = ("collision", "contact", "success", "safe_success")


def _parse_list(text: str, known: tuple[str, ...], what: str) -> list[str]:
    items = list(known) if text == "all" else [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in items if t not in known]
    if unknown or not items:
        raise ValueError(f"unknown {what} {unknown or text!r}; choose from {', '.join(known)} or 'all'")
    return items


def _run(task: tuple[int, int, str, str, str | None, int]) -> EpisodeResult:
    seed, key, condition, config, log_dir, stride = task
    result = run_episode(
        make_episode(seed, key), condition, config, keep_log=log_dir is not None, stride=stride
    )
    if log_dir is not None:
        path = Path(log_dir) / f"{config}_{condition}_{key:04d}.json"
        path.write_text(json.dumps({"key": key, "condition": condition, "config": config, **result.log}))
        result.log = {}
    return result


def _value(r: EpisodeResult, metric: str) -> float:
    return float(r.safe_success if metric == "safe_success" else getattr(r, metric))


def aggregate(results: list[EpisodeResult], conditions: list[str], configs: list[str]) -> dict:
    out: dict = {}
    for cfg in configs:
        out[cfg] = {}
        for cond in conditions:
            rs = [r for r in results if r.config == cfg and r.condition == cond]
            entry = {m: 100.0 * float(np.mean([_value(r, m) for r in rs])) for m in METRICS}
            entry["episodes"] = len(rs)
            entry["peak_displacement_mm_median"] = float(np.median([r.peak_displacement_mm for r in rs]))
            entry["steps_corrected"] = 100.0 * float(np.mean([r.steps_corrected for r in rs]))
            entry["infeasible_steps"] = int(sum(r.infeasible_steps for r in rs))
            out[cfg][cond] = entry
        out[cfg]["mean"] = {
            m: float(np.mean([out[cfg][c][m] for c in conditions])) for m in (*METRICS, "steps_corrected")
        }
        out[cfg]["mean"]["episodes"] = sum(out[cfg][c]["episodes"] for c in conditions)
        # Which link the scene's hazard threatens: the forearm scenes are where coverage shows.
        out[cfg]["by_link"] = {}
        for link in sorted({r.target_link for r in results}):
            rs = [r for r in results if r.config == cfg and r.target_link == link]
            out[cfg]["by_link"][link] = {
                m: 100.0 * float(np.mean([_value(r, m) for r in rs])) for m in METRICS
            }
            out[cfg]["by_link"][link]["episodes"] = len(rs)
    return out


def permutation_p(diffs: np.ndarray, rng: np.random.Generator, n_perm: int = 20000) -> float:
    """Two-sided paired sign-flip test on per-scene mean differences (exact when small)."""
    n = diffs.size
    observed = abs(diffs.mean())
    if n <= 16:
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
    else:
        signs = rng.choice((-1.0, 1.0), size=(n_perm, n))
    null = np.abs((signs * diffs).mean(axis=1))
    return float(np.mean(null >= observed - 1e-12))


def holm(pvalues: dict[str, float]) -> dict[str, float]:
    order = sorted(pvalues, key=pvalues.get)
    m = len(order)
    adjusted, running = {}, 0.0
    for i, name in enumerate(order):
        running = max(running, min(1.0, (m - i) * pvalues[name]))
        adjusted[name] = running
    return adjusted


def paired(results: list[EpisodeResult], configs: list[str], baseline: str, seed: int) -> dict:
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
        adj = holm(raw) if raw else {}
        out[metric] = {
            cfg: {"difference_pp": diffs_pp[cfg], "p": raw[cfg], "p_holm": adj[cfg]} for cfg in raw
        }
    return out


def markdown(summary: dict, conditions: list[str], configs: list[str], stats: dict | None) -> str:
    lines = [
        "| condition | " + " | ".join(configs) + " |",
        "|---|" + "---:|" * len(configs),
    ]
    for cond in [*conditions, "mean"]:
        cells = []
        for cfg in configs:
            e = summary[cfg][cond]
            cells.append(f"{e['collision']:.1f} / {e['success']:.1f} / {e['safe_success']:.1f}")
        name = "**mean**" if cond == "mean" else cond
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for link in summary[configs[0]]["by_link"]:
        cells = []
        for cfg in configs:
            e = summary[cfg]["by_link"][link]
            cells.append(f"{e['collision']:.1f} / {e['success']:.1f} / {e['safe_success']:.1f}")
        lines.append(f"| {link} scenes (all conditions) | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("C / S / SS: collision / task success / safe-success (%).")
    if stats:
        lines += [
            "",
            "Paired differences against `unshielded` (mean over conditions, percentage points;",
            "sign-flip permutation test over scene averages, Holm-Bonferroni across configurations):",
            "",
            "| metric | configuration | difference (pp) | p | p (Holm) |",
            "|---|---|---:|---:|---:|",
        ]
        for metric, rows in stats.items():
            for cfg, v in rows.items():
                lines.append(
                    f"| {metric} | {cfg} | {v['difference_pp']:+.1f} | {v['p']:.4f} | {v['p_holm']:.4f} |"
                )
    return "\n".join(lines)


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
    p = argparse.ArgumentParser(prog="edge-runtime evaluate", description=__doc__)
    p.add_argument("--conditions", default="all", help=f"comma list of {', '.join(CONDITIONS)}, or all")
    p.add_argument(
        "--configs", default="unshielded,multilink-oracle", help=f"comma list of {', '.join(CONFIGS)}, or all"
    )
    p.add_argument(
        "--episodes", type=int, default=8, help="episodes per condition (same keys for every config)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", type=Path, help="write results JSON here")
    p.add_argument("--markdown", type=Path, help="write the Markdown table here")
    p.add_argument("--log-dir", type=Path, help="write one per-step log per episode here")
    p.add_argument("--stride", type=int, default=5, help="control steps between optical-flow updates")
    p.add_argument(
        "--report",
        choices=("protection", "perception"),
        default="protection",
        help="perception: fit and tracking accuracy instead of the protection table",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        conditions = _parse_list(args.conditions, CONDITIONS, "condition")
        configs = _parse_list(args.configs, CONFIGS, "configuration")
        if args.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
        if args.workers < 1:
            raise ValueError(f"--workers must be at least 1, got {args.workers}")
        if args.stride < 1:
            raise ValueError(f"--stride must be at least 1, got {args.stride}")
    except ValueError as exc:
        print(f"edge-runtime evaluate: {exc}", file=sys.stderr)
        return 2
    if args.report == "perception":
        return _perception(args, conditions)
    if args.log_dir is not None:
        args.log_dir.mkdir(parents=True, exist_ok=True)
    log_dir = str(args.log_dir) if args.log_dir else None
    tasks = [
        (args.seed, k, c, g, log_dir, args.stride)
        for c in conditions
        for g in configs
        for k in range(args.episodes)
    ]
    results: list[EpisodeResult] = []
    with Pool(args.workers) as pool:
        for i, r in enumerate(pool.imap_unordered(_run, tasks, chunksize=2), 1):
            results.append(r)
            if sys.stderr.isatty() or i % max(1, len(tasks) // 10) == 0:
                bar = "#" * int(30 * i / len(tasks))
                end = "" if sys.stderr.isatty() else "\n"
                print(f"\revaluate [{bar:30s}] {i}/{len(tasks)}", end=end, file=sys.stderr)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    summary = aggregate(results, conditions, configs)
    stats = paired(results, configs, "unshielded", args.seed) if "unshielded" in configs else None
    table = markdown(summary, conditions, configs, stats)
    print(table)
    if args.json is not None:
        doc = {
            "command": "edge-runtime evaluate " + " ".join(argv if argv is not None else sys.argv[1:]),
            "seed": args.seed,
            "episodes_per_condition": args.episodes,
            "results": summary,
            "paired_vs_unshielded": stats,
        }
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    if args.markdown is not None:
        args.markdown.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
