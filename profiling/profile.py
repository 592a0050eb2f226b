"""`profile`: latency characterization of each runtime workload on a named device.

Workloads here: `barrier` (the shield step, CPU). Each prints a readable table, or one JSON
object with --json; --out DIR also writes <workload>_<device>.json and .md there.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

WORKLOADS = ("barrier",)
CPU_ONLY = {"barrier": "the barrier QP is microsecond-scale; an accelerator dispatch costs more"}


def available_devices() -> tuple[list[str], str]:
    """OpenVINO's device list (full names), or CPU alone with the reason."""
    try:
        import openvino as ov
    except ImportError:
        return ["CPU"], "OpenVINO is not installed (pip install 'edge-runtime[policy]')"
    core = ov.Core()
    return list(core.available_devices), ""


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy

    return {"cpu": cpu, "python": platform.python_version(), "numpy": numpy.__version__}


def _progress(i: int, n: int, label: str) -> None:
    """A one-line progress bar on stderr (only on a terminal)."""
    if sys.stderr.isatty() and (i % max(1, n // 50) == 0 or i == n):
        bar = "#" * int(30 * i / n)
        print(f"\r{label:20s} [{bar:30s}] {i}/{n}", end="" if i < n else "\n", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="profile", description=__doc__)
    parser.add_argument("--device", default="cpu", choices=("cpu", "gpu", "npu"))
    parser.add_argument("--workload", default="barrier", help=f"one of {', '.join(WORKLOADS)}")
    parser.add_argument("-n", type=int, default=2000, help="timed samples per workload")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--out", type=Path, help="also write JSON and Markdown into this folder")
    args = parser.parse_args(argv)

    if args.workload not in WORKLOADS:
        print(
            f"profile: unknown workload {args.workload!r}; available: {', '.join(WORKLOADS)}", file=sys.stderr
        )
        return 2
    if args.n < 1:
        print(f"profile: -n must be at least 1, got {args.n}", file=sys.stderr)
        return 2
    device = args.device.upper()
    if device != "CPU":
        devices, why = available_devices()
        if not any(d.startswith(device) for d in devices):
            extra = f" ({why})" if why else ""
            print(
                f"profile: device {device} is not available on this machine{extra}; "
                f"available: {', '.join(devices)}",
                file=sys.stderr,
            )
            return 2
        if args.workload in CPU_ONLY:
            print(
                f"profile: workload {args.workload} runs on CPU only: {CPU_ONLY[args.workload]}",
                file=sys.stderr,
            )
            return 2

    from . import barrier_bench

    result = barrier_bench.run(n=args.n, seed=args.seed, progress=_progress)
    result["machine"] = machine()
    table = barrier_bench.markdown(result)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = args.out / f"{args.workload}_{device.lower()}"
        stem.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
        cmd = f"profile --device {args.device} --workload {args.workload} -n {args.n} --seed {args.seed}"
        stem.with_suffix(".md").write_text(f"`{cmd}` on {result['machine']['cpu']}\n\n{table}\n")
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
