"""`profile`: latency (and, where RAPL is readable, energy) of each workload on a named device.

Workloads in this build: `barrier` (the shield step, CPU only, against the paper's CVXPY+OSQP
formulation in the same run), `chunk` (the chunk pass, on chunks from benchmark episodes, against
its numpy reference), `flow` and `policy`: the scripted waypoint policy by default, or
pi0.5 on OpenVINO with `--policy-config released,deployed` (random weights of the real
architecture; see policy_bench.py). `--workload all` runs every workload available on the
device. One workload prints its own JSON object (top-level p50_ms/p99_ms); several print
{"device", "workloads": {...}}.
--out DIR writes <workload>_<device>.json, .md and a latency plot (.png) there.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge_runtime.app.console import HelpFormatter, Refused
from edge_runtime.app.progress import Progress

from .profile_report import markdown, plot

WORKLOADS = ("barrier", "flow", "policy", "chunk", "planner")
CPU_ONLY = {
    "barrier": "the barrier QP is microsecond-scale; an accelerator dispatch costs more",
    "policy": "the scripted policy is plain numpy (pi0.5 runs on any device: --policy-config)",
    "flow": "sparse LK on a few dozen points is shorter than an accelerator dispatch",
    "chunk": "the chunk pass is a small QP over one chunk, in the policy worker on the CPU",
    "planner": "OMPL's sampling planner runs on the CPU, in a thread of its own",
}
ELSEWHERE = {  # reset-time workloads: measured where they run, not by this harness
    "detector": "Grounding DINO runs once per episode; `edge-runtime run` reports its p50/p99 (detector)",
    "namer": "the namer runs once per episode; `edge-runtime run` reports its p50/p99 (namer)",
}


def available_devices() -> tuple[list[str], str]:
    """OpenVINO's device list, or CPU alone with the reason."""
    try:
        import openvino as ov
    except ImportError:
        return ["CPU"], "OpenVINO is not installed"
    return list(ov.Core().available_devices), ""


def machine() -> dict:
    from edge_runtime.device_resolution import cpu_name

    return {"cpu": cpu_name(), "python": platform.python_version(), "numpy": np.__version__}


_progress = Progress()  # one tqdm bar per workload and phase, on stderr


def _policy_bench(n: int, seed: int, progress, paced_n: int = 0) -> tuple[dict, Callable[[], object]]:
    from edge_runtime.policy.observation import Observation
    from edge_runtime.policy.scripted import WaypointPolicy

    rng = np.random.default_rng(seed)
    policy = WaypointPolicy(rng.uniform(-1, 1, 5))
    states = rng.uniform(-1, 1, (n + 20, 5))
    times = []
    for i, q in enumerate(states):
        t0 = time.perf_counter()
        policy(Observation(q))
        if i >= 20:
            times.append((time.perf_counter() - t0) * 1e3)
        progress(i + 1, len(states), "policy (scripted)")
    p50, p99 = np.percentile(times, (50, 99))
    result = {
        "workload": "policy",
        "implementation": "scripted joint-space waypoint policy, 10-action chunks",
        "device": "CPU",
        "n": len(times),
        "p50_ms": float(p50),
        "p99_ms": float(p99),
        "samples_ms": times,
    }
    return result, lambda: policy(Observation(states[0]))


def _barrier_bench(n: int, seed: int, progress, paced_n: int = 300) -> tuple[dict, Callable[[], object]]:
    from . import barrier_bench

    result = barrier_bench.run(n=n, seed=seed, progress=progress, paced_n=paced_n)
    sample = barrier_bench.sample_states(barrier_bench.so101_shield(), 1, seed)[0]
    shield = barrier_bench.so101_shield(barrier_bench.ShieldConfig(command_limit=3.0))
    shield.reset(sample.q, [sample.hazard])
    return result, lambda: shield.filter(sample.q, sample.u_nom, [sample.hazard])


def _flow_bench(n: int, seed: int, progress, paced_n: int = 300, pace_s: float = 0.05):
    """Tracker updates on a rendered sequence (escape 300, stride 5: frames 0.25 s apart),
    deployed (ROI) and full-frame variants on the same frames, with the OpenCV threads of the
    default device map; then the deployed variant paced (a 50 ms sleep before each update)."""
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
    from edge_runtime.perception.flow import FlowConfig, FlowTracker

    from .perception_report import rendered_sequence

    threads = load_device_map(DEVICE_MAPS_DIR / "sim.yaml").flow_options.apply()
    frames, fit = rendered_sequence(seed, key=4, condition="escape300", count=20)
    variants = {"roi": FlowConfig(), "full-frame": FlowConfig(use_roi=False)}
    times: dict[str, list[float]] = {k: [] for k in variants}
    done = 0
    while done < n:
        for name, cfg in variants.items():
            tracker = FlowTracker(cfg)
            tracker.reset(frames[0], fit)
            for f in frames[1:]:
                times[name].append(tracker.update(f).ms)
        done += len(frames) - 1
        progress(min(done, n), n, "flow")
    paced: list[float] = []
    while len(paced) < paced_n:
        tracker = FlowTracker(variants["roi"])
        tracker.reset(frames[0], fit)
        for f in frames[1:]:
            time.sleep(pace_s)
            paced.append(tracker.update(f).ms)
        progress(min(len(paced), paced_n), paced_n, "flow (paced)")
    p = {k: np.percentile(v[:n], (50, 99)) for k, v in times.items()}
    q = np.percentile(paced[:paced_n], (50, 99)) if paced_n else (np.nan, np.nan)
    result = {
        "workload": "flow",
        "implementation": (
            f"pyramidal LK forward/backward on a region of interest (deployed), {threads} thread(s)"
        ),
        "device": "CPU",
        "opencv_threads": threads,
        "n": min(n, len(times["roi"])),
        "p50_ms": float(p["roi"][0]),
        "p99_ms": float(p["roi"][1]),
        "paced": (
            {"pace_ms": 1e3 * pace_s, "n": paced_n, "p50_ms": float(q[0]), "p99_ms": float(q[1])}
            if paced_n
            else {}
        ),
        "full_frame": {"p50_ms": float(p["full-frame"][0]), "p99_ms": float(p["full-frame"][1])},
        "samples_ms": times["roi"][:n],
    }
    tracker = FlowTracker(variants["roi"])
    tracker.reset(frames[0], fit)
    return result, lambda: tracker.update(frames[1])


def _chunk_bench(
    n: int, seed: int, progress, paced_n: int = 0, episodes: int = 6
) -> tuple[dict, Callable[[], object]]:
    from . import chunk_pass_bench

    return chunk_pass_bench.run(n, seed, progress, paced_n, episodes)


BENCHES = {"barrier": _barrier_bench, "flow": _flow_bench, "policy": _policy_bench}  # chunk: below
POLICY_CONFIGS = ("scripted", "released", "deployed")


def default_out_dir() -> Path:
    """profiling/results/<host>-<date>/ under the working directory: one folder per machine and day."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "_", platform.node() or "host")
    return Path("profiling") / "results" / f"{host}-{time.strftime('%Y-%m-%d')}"


def main(argv: list[str] | None = None) -> int:
    from edge_runtime.app.extras import run_command

    return run_command("profile", lambda: _main(argv))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="profile", description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument(
        "--device", default="cpu", choices=("cpu", "gpu", "npu"), help="where the workloads run"
    )
    parser.add_argument("--workload", default="all", help=f"all, or a comma list of {', '.join(WORKLOADS)}")
    parser.add_argument("-n", type=int, default=2000, help="timed samples per workload")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampled states and frames")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write JSON, Markdown and a PNG plot into this folder (unset: profiling/results/<host>-<date>)",
    )
    parser.add_argument("--no-files", action="store_true", help="print only; write no files")
    parser.add_argument("--energy-repeats", type=int, default=200, help="isolated calls per energy figure")
    parser.add_argument(
        "--paced",
        type=int,
        default=300,
        help="barrier, flow, chunk: samples timed after a 50 ms sleep each, as in the 20 Hz loop (0: none)",
    )
    parser.add_argument(
        "--policy-config",
        default="scripted",
        help="policy workload: scripted, or a comma list of pi0.5 serving configs (released, deployed)",
    )
    parser.add_argument("--policy-calls", type=int, default=50, help="timed calls per pi0.5 config")
    parser.add_argument(
        "--chunk-episodes",
        type=int,
        default=6,
        help="chunk workload: deployed-chunk episodes whose chunks are timed (three conditions in turn)",
    )
    parser.add_argument(
        "--planner-problems",
        type=int,
        default=12,
        help="planner workload: blocked scenes of --seed planned from start to goal",
    )
    parser.add_argument(
        "--policy",
        choices=("local", "remote", "act"),
        default="local",
        help="policy workload: in this process, served by a lerobot PolicyServer (--server), or an "
        "exported ACT on OpenVINO (--act-export)",
    )
    parser.add_argument(
        "--act-export",
        help="act policy: `edge-runtime export act` directories, comma-separated (one per weights)",
    )
    parser.add_argument(
        "--server", default="127.0.0.1:8080", help="remote policy: the PolicyServer's address"
    )
    parser.add_argument(
        "--policy-type", default="act", help="remote policy: lerobot policy type (act, pi05, ...)"
    )
    parser.add_argument(
        "--pretrained", help="remote policy: a path or Hugging Face id, as the server sees it"
    )
    parser.add_argument("--actions-per-chunk", type=int, default=50, help="remote policy: actions a chunk")
    parser.add_argument(
        "--policy-arch", default="bench", help="pi0.5 random-weight architecture (bench, tiny)"
    )
    parser.add_argument(
        "--weights",
        help="policy: a comma list of weight storages (f32, f16, int8) for the precision table",
    )
    parser.add_argument(
        "--precision",
        help="policy: a comma list of inference precision hints (f32, bf16, f16) for the precision table",
    )
    return parser


@dataclass
class ProfilePlan:
    """What the arguments ask for, checked once."""

    requested: list[str]
    device: str
    policy_configs: list[str]
    pi05: bool
    want_table: bool
    table_weights: list[str]
    table_precisions: list[str]


def _policy_plan(args) -> tuple[list[str], bool, list[str], list[str]]:
    """pi0.5's configurations and precision table (weights, precisions), checked."""
    table_weights = [w.strip() for w in (args.weights or "f32").split(",")]
    table_precisions = [p.strip() for p in (args.precision or "f32").split(",")]
    want_table = args.weights is not None or args.precision is not None
    if want_table and args.policy_config == "scripted":
        args.policy_config = "deployed"  # the table is pi0.5's: its deployed shape unless told
    from .policy_bench import PRECISIONS, WEIGHT_CHOICES

    bad_table = [w for w in table_weights if w not in WEIGHT_CHOICES] + [
        p for p in table_precisions if p not in PRECISIONS
    ]
    if bad_table:
        raise Refused(
            f"--weights takes {', '.join(WEIGHT_CHOICES)} and --precision {', '.join(PRECISIONS)}; "
            f"got {', '.join(bad_table)}"
        )
    policy_configs = [c.strip() for c in args.policy_config.split(",")]
    bad = [c for c in policy_configs if c not in POLICY_CONFIGS]
    if bad or ("scripted" in policy_configs and len(policy_configs) > 1):
        raise Refused(
            f"--policy-config {args.policy_config!r}: give scripted, or a comma list of released, deployed"
        )
    return policy_configs, want_table, table_weights, table_precisions


def _plan(args) -> ProfilePlan:
    policy_configs, want_table, table_weights, table_precisions = _policy_plan(args)
    pi05 = policy_configs != ["scripted"]
    if args.out is None and not args.no_files:
        args.out = default_out_dir()
    if args.no_files:
        args.out = None
    if pi05 and "policy" in (args.workload.split(",") if args.workload != "all" else WORKLOADS):
        missing = [m for m in ("openvino", "torch") if importlib.util.find_spec(m) is None]
        if missing:
            from edge_runtime.app.extras import EXTRAS

            why = "; ".join(f"{m}: {EXTRAS[m]}" for m in missing)
            raise Refused(f"pi0.5 needs {' and '.join(missing)}, not installed ({why})")
    requested = list(WORKLOADS) if args.workload == "all" else [w.strip() for w in args.workload.split(",")]
    for w in requested:
        if w in ELSEWHERE:
            raise Refused(f"workload {w!r} is not profiled here: {ELSEWHERE[w]}")
        if w not in WORKLOADS:
            raise Refused(f"unknown workload {w!r}; available: {', '.join(WORKLOADS)}")
    for flag, value in (("-n", args.n), ("--planner-problems", args.planner_problems)):
        if value < 1:
            raise Refused(f"{flag} must be at least 1, got {value}")
    if args.chunk_episodes < 1:
        raise Refused(f"--chunk-episodes must be at least 1, got {args.chunk_episodes}")
    device = args.device.upper()
    if device != "CPU":
        devices, why = available_devices()
        if not any(d.startswith(device) for d in devices):
            extra = f" ({why})" if why else ""
            raise Refused(
                f"device {device} is not available on this machine{extra}; available: {', '.join(devices)}"
            )
        runnable = [
            w for w in requested if w not in CPU_ONLY or (w == "policy" and (pi05 or args.policy == "act"))
        ]
        if not runnable:
            why = "; ".join(f"{w}: {CPU_ONLY[w]}" for w in requested)
            raise Refused(f"no workload of this build runs on {device} ({why})")
        requested = runnable
    return ProfilePlan(requested, device, policy_configs, pi05, want_table, table_weights, table_precisions)


def _policy_workload(args, plan: ProfilePlan) -> tuple[dict, Callable]:
    if args.policy == "act":
        from . import act_bench

        if not args.act_export:
            raise Refused("--policy act needs --act-export DIR[,DIR...]")
        try:
            return act_bench.run(
                [Path(d) for d in args.act_export.split(",")],
                args.policy_calls,
                args.seed,
                args.device,
                _progress,
            )
        except RuntimeError as exc:
            raise Refused(str(exc)) from None
    if args.policy == "remote":
        from . import remote_policy_bench

        if args.pretrained is None:
            raise Refused("--policy remote needs --pretrained (path or id)")
        from edge_runtime.policy.lerobot_async import RemotePolicyUnavailable

        try:
            return remote_policy_bench.run(
                args.server,
                args.policy_type,
                args.pretrained,
                args.policy_calls,
                args.seed,
                _progress,
                args.actions_per_chunk,
            )
        except RemotePolicyUnavailable as exc:
            raise Refused(str(exc)) from None
    from . import policy_bench

    configs, device = plan.policy_configs, plan.device
    result, call = policy_bench.run(
        configs, args.policy_calls, args.seed, device, _progress, args.policy_arch
    )
    if plan.want_table:
        result["precision_table"] = policy_bench.precision_table(
            configs[-1],
            plan.table_weights,
            plan.table_precisions,
            args.policy_calls,
            args.seed,
            device,
            _progress,
            args.policy_arch,
        )
    return result, call


def _workload(w: str, args, plan: ProfilePlan) -> tuple[dict, Callable]:
    if w == "policy" and (args.policy in ("act", "remote") or plan.pi05):
        return _policy_workload(args, plan)
    if w == "chunk":
        return _chunk_bench(args.n, args.seed, _progress, args.paced, args.chunk_episodes)
    if w == "planner":
        from . import planner_bench

        return planner_bench.run(args.planner_problems, args.seed, _progress)
    return BENCHES[w](args.n, args.seed, _progress, args.paced)


def _command(args, plan: ProfilePlan, results: dict) -> str:
    """The command that reproduces these results (written beside them)."""
    cmd = f"profile --device {args.device} --workload {args.workload} --seed {args.seed}"
    stepped = any(w in results for w in ("barrier", "flow", "chunk"))
    if stepped or not (plan.pi05 or args.policy == "remote"):
        cmd += f" -n {args.n}"
    if args.policy == "act" and "policy" in results:
        cmd += f" --policy act --act-export {args.act_export} --policy-calls {args.policy_calls}"
    elif args.policy == "remote" and "policy" in results:
        cmd += f" --policy remote --server {args.server} --policy-type {args.policy_type}"
        cmd += f" --pretrained {args.pretrained} --actions-per-chunk {args.actions_per_chunk}"
        cmd += f" --policy-calls {args.policy_calls}"
    elif plan.pi05:
        cmd += f" --policy-config {args.policy_config} --policy-calls {args.policy_calls}"
        cmd += f" --policy-arch {args.policy_arch}"
    if args.paced != 300 and stepped:
        cmd += f" --paced {args.paced}"
    if args.chunk_episodes != 6 and "chunk" in results:
        cmd += f" --chunk-episodes {args.chunk_episodes}"
    if "planner" in results:
        cmd += f" --planner-problems {args.planner_problems}"
    if plan.want_table:
        cmd += f" --weights {','.join(plan.table_weights)} --precision {','.join(plan.table_precisions)}"
    return cmd


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    try:
        plan = _plan(args)
    except Refused as exc:
        print(f"profile: {exc}", file=sys.stderr)
        return 2
    from edge_runtime.app.energy import open_meter

    meter, why = open_meter("rapl-psys")
    if meter is not None:
        meter.measure_idle(2.0)
    results = {}
    for w in plan.requested:
        try:
            result, call = _workload(w, args, plan)
        except Refused as exc:
            print(f"profile: {exc}", file=sys.stderr)
            return 2
        if meter is not None:
            result["energy"] = {"available": True, **meter.per_invocation(call, args.energy_repeats)}
        else:
            result["energy"] = {"available": False, "reason": why}
        results[w] = result
    info = machine()
    table = markdown(results)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = args.out / f"{'_'.join(results)}_{plan.device.lower()}"
        cmd = _command(args, plan, results)
        doc = {"command": cmd, "machine": info, "workloads": results}
        stem.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
        stem.with_suffix(".md").write_text(f"`{cmd}` on {info['cpu']}\n\n{table}\n")
        plot(results, stem.with_suffix(".png"))
        print(f"profile: wrote {stem}.json, .md and .png", file=sys.stderr)
    if args.json:
        slim = {k: {kk: vv for kk, vv in v.items() if kk != "samples_ms"} for k, v in results.items()}
        doc = (
            {**slim[plan.requested[0]], "machine": info}
            if len(slim) == 1
            else {"device": plan.device, "machine": info, "workloads": slim}
        )
        print(json.dumps(doc, indent=2))
    else:
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
