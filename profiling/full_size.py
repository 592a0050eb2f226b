"""The real size: pi0.5's full architecture (lerobot's pi05_base, 3.35 B parameters) with random
weights, exported to OpenVINO with int8 weights and called once on the CPU.

    python -m profiling.full_size --out /tmp/pi05-full [--weights int8] [--arch pi05]

The whole model in f32 is 13.4 GB, and converting it at once would hold it next to its
converted copy. So each graph is built on its own: the model is created on PyTorch's meta device
(shapes, no memory), and only the parameters that the graph being converted reads are filled with
random values; they are dropped again once that graph is compressed and saved. Peak memory is then
the largest graph's (the Gemma 2B stack, about 8 GB in f32) plus its compressed copy.

Both stages run in child processes so that each one's peak resident memory is its own. Writes
profiling/results/pi05_full_size.json and .md: peak RSS of the export and of the call, the IR's
size on disk, compile time and the call's per-part latency (deployed shape: two cameras, 64
tokens, five flow steps).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
# Which parameters (by lerobot's names) each graph reads; everything else stays on the meta device.
GRAPH_PARAMETERS = {
    "encode": (
        "paligemma_with_expert.paligemma.model.vision_tower.",
        "paligemma_with_expert.paligemma.model.multi_modal_projector.",
        "paligemma_with_expert.paligemma.model.language_model.embed_tokens.",
    ),
    "cache": ("paligemma_with_expert.paligemma.model.language_model.",),
    "denoise": ("paligemma_with_expert.gemma_expert.", "action_", "time_mlp_"),
}


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _export(arch: str, out: Path, weights: str, seed: int) -> dict:
    import torch

    from edge_runtime.policy.pi05 import model as model_mod
    from edge_runtime.policy.pi05.config import NAMED_SPECS, SERVING_CONFIGS, ServingShape
    from edge_runtime.policy.pi05.export import export

    spec = NAMED_SPECS[arch]
    with torch.device("meta"):
        model = model_mod.Pi05Model(spec).eval()
    for name, values in (  # the buffers are computed, not learned: build them for real
        ("time_freq", model_mod.time_frequencies(spec)),
        ("rope_freq", model_mod.rope_frequencies(spec.vlm.head_dim)),
    ):
        hi, lo = model_mod.split_f16(values)
        setattr(model, f"{name}_hi", hi)
        setattr(model, f"{name}_lo", lo)
    generator = torch.Generator().manual_seed(seed)
    filled: dict[str, float] = {}

    def _slots(prefixes: tuple[str, ...]):
        for module_name, module in model.named_modules():
            for leaf, param in list(module._parameters.items()):
                full = f"{module_name}.{leaf}" if module_name else leaf
                if param is not None and full.startswith(prefixes):
                    yield module, leaf, param

    @contextlib.contextmanager
    def around(graph: str):
        t0 = time.perf_counter()
        slots = list(_slots(GRAPH_PARAMETERS[graph]))
        with torch.no_grad():
            for module, leaf, param in slots:
                fan_in = param.shape[-1] if param.ndim > 1 else 1
                values = torch.randn(param.shape, generator=generator)
                values *= 0.1 if param.ndim == 1 else fan_in**-0.5
                module._parameters[leaf] = torch.nn.Parameter(values, requires_grad=False)
        try:
            yield
        finally:
            for module, leaf, param in slots:
                module._parameters[leaf] = torch.nn.Parameter(
                    torch.empty(param.shape, device="meta"), requires_grad=False
                )
            filled[graph] = round(time.perf_counter() - t0, 1)

    serving = SERVING_CONFIGS["deployed"]
    shape = ServingShape(serving["cameras"], serving["text_tokens"], spec.chunk_size)
    t0 = time.perf_counter()
    manifest = export(
        model, out, shape, weights=weights, source={"random_config": arch, "seed": seed}, around_graph=around
    )
    return {
        "parameters": manifest["parameters"],
        "weights": weights,
        "export_s": round(time.perf_counter() - t0, 1),
        "graph_s": filled,
        "ir_bytes": {g: v["bin_bytes"] for g, v in manifest["graphs"].items()},
        "peak_rss_mib": round(_peak_rss_mib(), 1),
    }


def _call(out: Path, steps: int, precision: str | None) -> dict:
    import numpy as np

    from edge_runtime.policy.pi05.runtime import Pi05Runtime

    rt = Pi05Runtime(out, device="CPU", steps=steps, precision=precision)
    rss_compiled = _peak_rss_mib()
    rng = np.random.default_rng(0)
    size = rt.spec.vision.image_size
    c, t = rt.shape.cameras, rt.shape.text_tokens
    images = rng.uniform(-1, 1, (c, 3, size, size)).astype(np.float32)
    tokens = rng.integers(0, rt.spec.vocab_size, t).astype(np.int64)
    noise = rng.standard_normal((rt.shape.chunk_size, rt.spec.max_action_dim)).astype(np.float32)
    calls = []
    for _ in range(2):  # the first call also pays for first-touch allocations
        chunk = rt.sample(images, np.ones(c, bool), tokens, np.ones(t, bool), noise)
        calls.append(chunk.timing.parts() | {"total_ms": chunk.timing.call_ms})
    return {
        "precision": precision or "device default",
        "compile_s": round(rt.compile_s, 1),
        "rss_after_compile_mib": round(rss_compiled, 1),
        "peak_rss_mib": round(_peak_rss_mib(), 1),
        "calls": calls,
        "finite": bool(np.all(np.isfinite(chunk.actions))),
    }


def _child(stage: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "profiling.full_size", "--stage", stage, "--out", str(args.out)]
    cmd += ["--arch", args.arch, "--weights", args.weights, "--seed", str(args.seed)]
    cmd += ["--steps", str(args.steps)]
    if args.precision:
        cmd += ["--precision", args.precision]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=7200)
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-15:])
        return {"failed": True, "returncode": proc.returncode, "stderr_tail": tail}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _block(text: str | None) -> list[str]:
    return ["```", text or "(no output)", "```"]


def markdown(doc: dict) -> str:
    e, c = doc["export"], doc["call"]
    lines = [f"`{doc['command']}` on {doc['machine']['cpu']} ({doc['machine']['memory_gib']} GiB)", ""]
    if e.get("failed"):
        return "\n".join([*lines, f"Export failed (exit {e['returncode']}):", "", *_block(e["stderr_tail"])])
    ir = e["ir_bytes"]
    lines += [
        f"pi0.5 full architecture, {e['parameters'] / 1e9:.2f} B parameters, {e['weights']} weights, random.",
        "",
        "| stage | figure |",
        "|---|---:|",
        f"| export: wall time | {e['export_s']:.0f} s |",
        f"| export: peak RSS | {e['peak_rss_mib'] / 1024:.1f} GiB |",
        *(f"| IR on disk: {g}.bin | {b / 2**20:,.0f} MiB |" for g, b in ir.items()),
        f"| IR on disk: total | {sum(ir.values()) / 2**30:.2f} GiB |",
    ]
    if c.get("failed"):
        failed = f"The call failed (exit {c['returncode']}):"
        return "\n".join([*lines, "", failed, "", *_block(c.get("stderr_tail"))])
    last = c["calls"][-1]
    lines += [
        f"| call: compile ({c['precision']}) | {c['compile_s']:.0f} s |",
        f"| call: RSS after compile | {c['rss_after_compile_mib'] / 1024:.1f} GiB |",
        f"| call: peak RSS | {c['peak_rss_mib'] / 1024:.1f} GiB |",
        *(f"| call {i + 1}: total | {x['total_ms']:,.0f} ms |" for i, x in enumerate(c["calls"])),
        *(f"| call 2: {k} | {v:,.0f} ms |" for k, v in last.items() if k != "total_ms"),
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m profiling.full_size", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="export directory (about 3.5 GB for int8)")
    parser.add_argument("--arch", default="pi05", help="random-weight architecture (pi05; tiny to try it)")
    parser.add_argument("--weights", default="int8", choices=("f32", "f16", "int8"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=5, help="flow steps in the timed call")
    parser.add_argument("--precision", help="inference precision hint for the call (default: the device's)")
    parser.add_argument("--stage", choices=("export", "call"), help=argparse.SUPPRESS)
    parser.add_argument("--results", type=Path, default=RESULTS, help="where the .json and .md go")
    args = parser.parse_args(argv)
    if args.stage == "export":
        print(json.dumps(_export(args.arch, args.out, args.weights, args.seed)))
        return 0
    if args.stage == "call":
        print(json.dumps(_call(args.out, args.steps, args.precision)))
        return 0
    import psutil

    from edge_runtime.device_resolution import cpu_name

    export = _child("export", args)
    call = _child("call", args) if not export.get("failed") else {"failed": True, "returncode": None}
    doc = {
        "command": f"python -m profiling.full_size --out DIR --arch {args.arch} --weights {args.weights}",
        "machine": {"cpu": cpu_name(), "memory_gib": round(psutil.virtual_memory().total / 2**30, 1)},
        "export": export,
        "call": call,
    }
    args.results.mkdir(parents=True, exist_ok=True)
    stem = args.results / f"pi05_full_size_{args.arch}_{args.weights}"
    stem.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
    stem.with_suffix(".md").write_text(markdown(doc) + "\n")
    print(markdown(doc))
    return 0 if not (export.get("failed") or call.get("failed")) else 1


if __name__ == "__main__":
    sys.exit(main())
