"""`profile`'s report: one table row per workload (p50, p99, paced, energy) with each workload's own
tables under it, and one latency histogram per workload."""

from __future__ import annotations

from pathlib import Path


def markdown(results: dict[str, dict]) -> str:
    """The workloads' table and, under it, each workload's own."""
    from . import barrier_bench

    out = [
        "| workload | implementation | p50 (ms) | p99 (ms) | n | paced p50 (ms) | paced p99 (ms) "
        "| energy above idle (J) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in results.items():
        e = r.get("energy", {})
        ej = f"{e['energy_j']:.4g}" if e.get("available") else f"unavailable: {e.get('reason', '-')}"
        paced = r.get("paced", {})
        pp = f"{paced['p50_ms']:.3f} | {paced['p99_ms']:.3f}" if "p50_ms" in paced else "- | -"
        figures = f"{r['p50_ms']:.3f} | {r['p99_ms']:.3f} | {r['n']}"
        out.append(f"| {name} | {r['implementation']} | {figures} | {pp} | {ej} |")
    if any("paced" in r for r in results.values()):
        out += [
            "",
            "Paced: a 50 ms sleep before each call, as the 20 Hz loop leaves between steps; the loop's "
            "own figures are `edge-runtime run --summary-json`'s.",
        ]
    if "barrier" in results:
        out += ["", barrier_bench.markdown(results["barrier"])]
    if "chunk" in results:
        from . import chunk_pass_bench

        out += ["", chunk_pass_bench.markdown(results["chunk"])]
    if "planner" in results:
        from . import planner_bench

        out += ["", planner_bench.markdown(results["planner"])]
    if "act" in results.get("policy", {}):
        from . import act_bench

        out += ["", act_bench.markdown(results["policy"])]
    if "staleness" in results.get("policy", {}):
        from . import remote_policy_bench

        out += ["", remote_policy_bench.markdown(results["policy"])]
    if "configs" in results.get("policy", {}):
        from . import policy_bench

        out += ["", policy_bench.markdown(results["policy"])]
        if "precision_table" in results["policy"]:
            out += ["", policy_bench.precision_markdown(results["policy"]["precision_table"])]
    return "\n".join(out)


def plot(results: dict[str, dict], path: Path) -> None:
    """One latency histogram per workload: titled with device and n, log counts so the tail shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.4), squeeze=False)
    for ax, (name, r) in zip(axes[0], results.items(), strict=True):
        ax.hist(r["samples_ms"], bins=60, color="#2a6")
        ax.set_yscale("log")
        ax.axvline(r["p50_ms"], color="k", lw=1, label=f"p50 {r['p50_ms']:.3f} ms")
        ax.axvline(r["p99_ms"], color="r", lw=1, label=f"p99 {r['p99_ms']:.3f} ms")
        ax.set_title(f"{name} on {r.get('device', 'CPU')}, n = {r['n']} (back to back)", fontsize=10)
        ax.set_xlabel("latency per call (ms)")
        ax.set_ylabel("calls (log scale)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
