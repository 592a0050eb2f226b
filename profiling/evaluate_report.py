"""The Markdown `evaluate` prints and writes, its plot against speed, and `--summarize`.

Built from the per-speed documents its JSON holds, so a committed result prints the same report
again without running anything.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .pooled import pooled, pooled_table


def _cell(e: dict) -> str:
    return f"{e['collision']:.1f} / {e['success']:.1f} / {e['safe_success']:.1f}"


def _p(p: float) -> str:
    return "< 0.0001" if p < 1e-4 else f"{p:.4f}"


def _kind_rows(summary: dict, configs: list[str]) -> list[str]:
    """Per scene kind (blocked, clear): each configuration's rates, times and interventions."""
    lines: list[str] = []
    kinds = summary[configs[0]].get("by_kind", {})
    if not kinds:
        return lines
    lines += [
        "",
        "Per scene kind (blocked: the unshielded sweep hits the hazard; clear: it misses it by 1 to 5 cm):",
        "",
        "| kind | configuration | C / S / SS (%) | feasible: C / S / SS (%) | time to success, median"
        " (s) | time vs unshielded | steps corrected (%) | holds (episodes) | recoveries |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for kind in kinds:
        for cfg in configs:
            e = summary[cfg]["by_kind"][kind]
            t = "-" if e["time_to_success_s"] is None else f"{e['time_to_success_s']:.2f}"
            ratio = e["time_ratio_vs_unshielded"]
            ratio = (
                "-" if ratio is None or cfg == "unshielded" else f"{ratio:.2f}x ({e['time_ratio_episodes']})"
            )
            lines.append(
                f"| {kind} ({e['scenes']} scenes, {e['episodes']} ep.) | {cfg} | {_cell(e)} "
                f"| {_cell(e['feasible'])} ({e['feasible']['episodes']}) | {t} | {ratio} "
                f"| {e['steps_corrected']:.1f} | {e['holds']} ({e['episodes_with_holds']}) "
                f"| {e['recoveries']} |"
            )
    return lines


def _paired_rows(stats: dict | None) -> list[str]:
    """The paired permutation tests against `unshielded`, Holm-corrected."""
    lines: list[str] = []
    if not stats:
        return lines
    any_row = next((v for rows in stats.values() for v in rows.values()), None)
    n = any_row["scenes"] if any_row else 0
    lines += [
        "",
        "Paired differences against `unshielded` (mean over conditions, percentage points; sign-flip",
        f"permutation test over {n} scene averages, Holm-Bonferroni across configurations):",
        "",
        "| metric | configuration | difference (pp) | p | p (Holm) |",
        "|---|---|---:|---:|---:|",
    ]
    for metric, rows in stats.items():
        for cfg, v in rows.items():
            if v["testable"]:
                p = f"{_p(v['p'])} | {_p(v['p_holm'])}"
            else:
                p = f"n/a: {v['scenes']} scenes cannot reach p < 0.05 | n/a"
            lines.append(f"| {metric} | {cfg} | {v['difference_pp']:+.1f} | {p} |")
    return lines


def markdown(summary: dict, conditions: list[str], configs: list[str], stats: dict | None) -> str:
    first = summary[configs[0]]["mean"]
    lines = [
        f"{first['episodes'] // max(1, len(conditions))} episodes per condition over "
        f"{first['scenes']} scenes; "
        "C / S / SS: collision / task success / safe-success (%).",
        "",
        "| condition | " + " | ".join(configs) + " |",
        "|---|" + "---:|" * len(configs),
    ]
    for cond in [*conditions, "mean"]:
        name = "**mean**" if cond == "mean" else cond
        lines.append(f"| {name} | " + " | ".join(_cell(summary[cfg][cond]) for cfg in configs) + " |")
    feas = [summary[cfg]["mean"]["feasible"] for cfg in configs]
    lines.append(
        f"| feasible episodes ({feas[0]['episodes']}) | " + " | ".join(_cell(f) for f in feas) + " |"
    )
    for kind in summary[configs[0]]["by_type"]:
        cells = [summary[cfg]["by_type"][kind] for cfg in configs]
        lines.append(
            f"| {kind} scenes ({cells[0]['scenes']}) | " + " | ".join(_cell(c) for c in cells) + " |"
        )
    lines += ["", "| | " + " | ".join(configs) + " |", "|---|" + "---:|" * len(configs)]
    stalled = [f"{summary[cfg]['mean']['stalled']:.1f}" for cfg in configs]
    lines.append("| stalled (%) | " + " | ".join(stalled) + " |")
    tts = [summary[cfg]["mean"]["time_to_success_s"] for cfg in configs]
    lines.append(
        "| time to success, median (s) | " + " | ".join("-" if t is None else f"{t:.2f}" for t in tts) + " |"
    )
    rec = [str(sum(summary[cfg][c]["recoveries"] for c in conditions)) for cfg in configs]
    lines.append("| recoveries | " + " | ".join(rec) + " |")
    optional_rows = (
        (
            "chunk_pass_ms",
            "chunk pass p50 / p99 ms (chunks changed)",
            lambda m: f"{m['p50']:.1f} / {m['p99']:.1f} ({m['corrected']} of {m['chunks']})",
        ),
        (
            "plan_ms",
            "planning p50 / p99 ms (plans, asked ahead of the stall, tuck fallbacks)",
            lambda m: (
                f"{m['p50']:.0f} / {m['p99']:.0f} ({m['plans']} plans, {m.get('ahead', 0)} ahead,"
                f" {m['fallbacks']} fell back)"
            ),
        ),
    )
    for key, label, fmt in optional_rows:
        if any(key in summary[cfg]["mean"] for cfg in configs):
            got = [summary[cfg]["mean"].get(key) for cfg in configs]
            lines.append(f"| {label} | " + " | ".join("-" if m is None else fmt(m) for m in got) + " |")
    lines += _kind_rows(summary, configs)
    lines += _paired_rows(stats)
    return "\n".join(lines)


def speed_table(by_speed: dict, configs: list[str]) -> str:
    """Collision and success against speed, over all and over guard-feasible episodes."""
    lines = [
        "| hazard speed (m/s) | configuration | collision (%) | success (%) | feasible: collision (%) "
        "| feasible: success (%) | episodes (feasible) | scenes |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for speed, doc in by_speed.items():
        for cfg in configs:
            m = doc["results"][cfg]["mean"]
            f = m["feasible"]
            lines.append(
                f"| {speed} | {cfg} | {m['collision']:.1f} | {m['success']:.1f} | {f['collision']:.1f} "
                f"| {f['success']:.1f} | {m['episodes']} ({f['episodes']}) | {m['scenes']} |"
            )
    return "\n".join(lines)


def plot_speeds(by_speed: dict, configs: list[str], path: Path) -> None:
    """Collision and success (guard-feasible episodes) against hazard speed, one line per config."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speeds = [float(s) for s in by_speed]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    for ax, metric, title in ((axes[0], "collision", "collision"), (axes[1], "success", "task success")):
        for cfg in configs:
            ys = [doc["results"][cfg]["mean"]["feasible"][metric] for doc in by_speed.values()]
            ax.plot(speeds, ys, marker="o", label=cfg)
        ax.set_xlabel("hazard speed (m/s)")
        ax.set_ylabel(f"{title}, feasible episodes (%)")
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(by_speed: dict, conditions: list[str], configs: list[str], hazards: int) -> str:
    """The Markdown that `evaluate` prints, from the per-speed documents its JSON holds."""
    tables = []
    for speed, doc in by_speed.items():
        table = markdown(doc["results"], conditions, configs, doc["paired_vs_unshielded"])
        tables.append(table if len(by_speed) == 1 else f"## Hazard speed {speed} m/s\n\n{table}")
    text = "\n\n".join(tables)
    if hazards > 1:
        text = (
            f"Every scene holds {hazards} hazards: the moving one and a still one beside the sweep "
            "(docs/benchmark.md); collision counts either.\n\n" + text
        )
    if len(by_speed) > 1:
        text = f"## Against hazard speed\n\n{speed_table(by_speed, configs)}\n\n{text}"
    counts = {speed: pooled(doc["scene_entries"], configs) for speed, doc in by_speed.items()}
    return (
        f"{text}\n\n## Counts over every condition\n\nSuccess and time over guard-feasible episodes; "
        f"time vs unshielded: the median of per-episode ratios where both succeed (episodes).\n\n"
        f"{pooled_table(counts)}"
    )


def summarize(path: Path) -> int:
    """Print the report of a JSON `evaluate` wrote, without running anything."""
    try:
        doc = json.loads(path.read_text())
        by_speed = doc["by_speed"] if "by_speed" in doc else {f"{doc['hazard_speeds'][0]:g}": doc}
        first = next(iter(by_speed.values()))["results"]
        configs = list(first)
        conditions = [c for c in first[configs[0]] if c not in ("mean", "by_type", "by_kind")]
        print(report(by_speed, conditions, configs, int(doc.get("hazards", 1))))
    except (OSError, ValueError, KeyError, TypeError, StopIteration) as exc:
        print(f"edge-runtime evaluate: --summarize {path}: not an evaluate JSON ({exc!r})", file=sys.stderr)
        return 2
    return 0
