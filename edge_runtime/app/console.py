"""What the commands print: `run`'s live status line, one line per episode and the summary; the
help layout and the one-line refusal (`Refused`) every command shares."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

import numpy as np

from ..telemetry import Telemetry

if TYPE_CHECKING:
    from .session import Session


class Refused(Exception):
    """What a command cannot start with (an argument, a missing part): one line on stderr, exit 2."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Help with each option's default said once: appended where the help does not say it already
    and the default is a value (not None, not an off switch)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        off = default is None or default is False or default is argparse.SUPPRESS
        if "default" in text or off or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def status_line(tel: Telemetry, ep: int, total: int, width: int = 80) -> str:
    """One status line of at most `width` characters: the least important fields go first when
    the terminal is narrow, and a figure not measured yet shows as "-", never "nan"."""
    s = tel.snapshot()
    b = s["latency"].get("barrier")
    c = s["counters"]
    h = s["hazard"].get("min_h_m")
    jitter = s["jitter"]["p99_ms"] if s["latency"].get("step") else None
    state = s["state"] if s["phase"] == "running" else f"{s['state']}: {s['phase']}"
    fields = [
        f"[{state}] ep {ep}/{total} step {c['steps']}",
        f"barrier {b['p50_ms']:.3f}/{b['p99_ms']:.3f} ms" if b else "barrier -",
        f"min h {1e3 * h:.1f} mm" if h is not None and np.isfinite(h) else "min h -",
        f"corrected {c['interventions']} held {c['holds']}",
        f"jitter p99 {jitter:.2f} ms" if jitter is not None and np.isfinite(jitter) else "jitter -",
    ]
    while len(fields) > 1 and len(" | ".join(fields)) > width:
        fields.pop()
    return " | ".join(fields)[:width]


def episode_lines(summaries: list[dict]) -> list[str]:
    """One line per simulated episode, with the benchmark's metric definitions."""
    if not summaries or "condition" not in summaries[0]:
        return []
    lines = [
        f"  {'ep':>3s} {'condition':11s} {'scene':9s} {'placement':9s} {'approach':9s} "
        f"{'collision':9s} {'success':7s} {'t (s)':>6s} {'stalled':7s} {'recoveries':>10s}"
    ]
    for e in summaries:
        t = e.get("time_to_success_s")
        lines.append(
            f"  {e['episode']:3d} {e['condition']:11s} {e['scene']['type']:9s} {e['scene']['placement']:9s} "
            f"{e['scene']['approach']:9s} {'yes' if e['collision'] else 'no':9s} "
            f"{'yes' if e['success'] else 'no':7s} {'-' if t is None else f'{t:.2f}':>6s} "
            f"{'yes' if e['stalled'] else 'no':7s} {e['recoveries']:10d}"
        )
    return lines


def summary_doc(run: Session, energy: dict, ended: dict | None = None) -> dict:
    """What `--summary-json` writes: every episode and the per-workload latencies; `ended`
    ({"asked": N, "why": reason or None}) says how many episodes were asked for and why the run
    stopped short of them."""
    s = run.tel.snapshot()
    return {
        "device_map": str(run.dmap.path),
        "seed": run.seed,
        "realtime": run.realtime,
        "episodes_asked": None if ended is None else ended["asked"],
        "ended_early": None if ended is None else ended["why"],
        "episodes": run.summaries,
        "counters": s["counters"],
        "latency": s["latency"],
        "jitter": s["jitter"],
        "energy": energy,
    }


def episodes_field(done: int, ended: dict | None) -> str:
    """ "episodes 3 of 4 (ended early: why)" when the run stopped short: never a silent short count."""
    if ended is None:
        return f"episodes {done}"
    text = f"episodes {done} of {ended['asked']}"
    if done < ended["asked"] or ended["why"] is not None:
        text += f" (ended early: {ended['why'] or 'unknown'})"
    return text


def summary_text(run: Session, energy: dict, ended: dict | None = None) -> str:
    s = run.tel.snapshot()
    c = s["counters"]
    lines = [
        *episode_lines(run.summaries),
        f"{episodes_field(c['episodes'], ended)} | collisions {c['collisions']} | contacts {c['contacts']} | "
        f"successes {c['successes']} | interventions {c['interventions']} of {c['steps']} steps | "
        f"holds {c['holds']} | infeasible {c['infeasible']} | overruns {c['overruns']} | "
        f"late chunks {c['chunks_late']} | recoveries {c['recoveries']}",
        f"loop jitter p50 {s['jitter']['p50_ms']:.2f} ms, p99 {s['jitter']['p99_ms']:.2f} ms",
    ]
    for name, lat in sorted(s["latency"].items()):
        lines.append(
            f"  {name:8s} p50 {lat['p50_ms']:8.3f} ms  p99 {lat['p99_ms']:8.3f} ms  ({lat['count']} calls)"
        )
    if energy.get("available"):
        lines.append(
            f"energy: {energy['energy_j']:.1f} J above the {energy['idle_w']:.1f} W idle floor "
            f"over {energy['seconds']:.1f} s"
        )
    else:
        lines.append(f"energy: unavailable ({energy['reason']})")
    lines.append(f"resident memory {s['memory']['rss_bytes'] / 2**20:.1f} MiB")
    lines.append(startup_line(s["startup"]))
    return "\n".join(lines)


def startup_line(startup: dict) -> str:
    """How long the first step took to come, and where that time went (the longest phases)."""
    first = startup["first_step_s"]
    if first is None:
        return "startup: no step was run"
    phases = sorted(((t, name) for name, t in startup["phases_s"].items() if t >= 0.05), reverse=True)
    parts = ", ".join(f"{name} {t:.1f} s" for t, name in phases)
    return f"startup: first step {first:.1f} s after the command started ({parts})"
