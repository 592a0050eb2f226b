"""Counts pooled over conditions, read from the scene entries that `evaluate --json` writes.

The per-condition tables average rates; a reader asking "how many feasible episodes collided at
this speed" wants counts over every episode of the speed. Built from the scene entries (not from
live results) so that a committed JSON prints the same table again with `evaluate --summarize`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BASELINE = "unshielded"


@dataclass
class KindCounts:
    """One scene kind under one configuration: its guard-feasible episodes and their outcomes."""

    feasible: int = 0
    successes: int = 0
    ratios: list[float] = field(default_factory=list)  # time to success / the baseline's, both succeed

    def cell(self, with_ratio: bool) -> str:
        if not self.feasible:
            return "-"
        text = f"{100.0 * self.successes / self.feasible:.1f} % of {self.feasible}"
        if with_ratio and self.ratios:
            text += f", {np.median(self.ratios):.2f}x ({len(self.ratios)})"
        return text


@dataclass
class PooledCounts:
    """One configuration at one speed, every condition together."""

    episodes: int = 0
    feasible: int = 0
    collisions: int = 0
    feasible_collisions: int = 0
    feasible_successes: int = 0
    by_kind: dict[str, KindCounts] = field(default_factory=dict)
    by_condition: dict[str, KindCounts] = field(default_factory=dict)

    def as_dict(self) -> dict:
        def counts(k: KindCounts) -> dict:
            ratio = float(np.median(k.ratios)) if k.ratios else None
            return {
                "feasible": k.feasible,
                "successes": k.successes,
                "time_ratio_vs_unshielded": ratio,
                "time_ratio_episodes": len(k.ratios),
            }

        return {
            "episodes": self.episodes,
            "feasible": self.feasible,
            "collisions": self.collisions,
            "feasible_collisions": self.feasible_collisions,
            "feasible_successes": self.feasible_successes,
            "by_kind": {kind: counts(k) for kind, k in self.by_kind.items()},
            "by_condition": {cond: counts(k) for cond, k in self.by_condition.items()},
        }


def pooled(scene_entries: list[dict], configs: list[str]) -> dict[str, PooledCounts]:
    """Per configuration, counts over every episode and condition in `scene_entries`.

    Time ratios pair each guard-feasible episode with the baseline's on the same key and
    condition, where both succeed; without the baseline there are none.
    """
    out = {cfg: PooledCounts() for cfg in configs}
    for scene in scene_entries:
        for episode in scene["episodes"].values():
            for cond, entry in episode["conditions"].items():
                feasible = bool(entry["feasible"]["guard"])
                outcomes = entry["outcomes"]
                base = outcomes.get(BASELINE)
                for cfg in configs:
                    o = outcomes.get(cfg)
                    if o is None:
                        raise ValueError(f"scene {scene['scene']}: no outcome for configuration {cfg!r}")
                    p = out[cfg]
                    p.episodes += 1
                    p.collisions += bool(o["collision"])
                    if not feasible:
                        continue
                    p.feasible += 1
                    p.feasible_collisions += bool(o["collision"])
                    p.feasible_successes += bool(o["success"])
                    for k in (
                        p.by_kind.setdefault(scene["kind"], KindCounts()),
                        p.by_condition.setdefault(cond, KindCounts()),
                    ):
                        k.feasible += 1
                        k.successes += bool(o["success"])
                        if (
                            cfg != BASELINE
                            and base is not None
                            and o["time_to_success_s"] is not None
                            and base["time_to_success_s"]
                        ):
                            k.ratios.append(o["time_to_success_s"] / base["time_to_success_s"])
    return out


def pooled_table(by_speed: dict[str, dict[str, PooledCounts]]) -> str:
    """One row per speed and configuration: counts, then success and time ratio per kind and condition."""
    kinds = sorted({k for per_cfg in by_speed.values() for p in per_cfg.values() for k in p.by_kind})
    conds = sorted({c for per_cfg in by_speed.values() for p in per_cfg.values() for c in p.by_condition})
    head = (
        "| hazard speed (m/s) | configuration | feasible episodes | collisions, feasible | collisions, all "
        "| feasible success | "
        + " | ".join(f"{k}: feasible success, time vs {BASELINE}" for k in kinds)
        + " | "
        + " | ".join(f"{c}: feasible success" for c in conds)
        + " |"
    )
    lines = [head, "|---:|---|" + "---:|" * (4 + len(kinds) + len(conds))]
    for speed, per_cfg in by_speed.items():
        for cfg, p in per_cfg.items():
            success = f"{100.0 * p.feasible_successes / p.feasible:.1f} %" if p.feasible else "-"
            cells = [
                speed,
                f"`{cfg}`",
                f"{p.feasible} of {p.episodes}",
                f"{p.feasible_collisions} of {p.feasible}",
                f"{p.collisions} of {p.episodes}",
                success,
                *(p.by_kind.get(k, KindCounts()).cell(with_ratio=cfg != BASELINE) for k in kinds),
                *(p.by_condition.get(c, KindCounts()).cell(with_ratio=False) for c in conds),
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
