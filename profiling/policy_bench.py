"""pi0.5 serving configurations on OpenVINO: per-call latency, its breakdown, and memory.

Each configuration (released, deployed; `config.SERVING_CONFIGS`) is exported once from the same
random weights of the `bench` architecture, in a child process, so this process never imports
torch and its resident memory is the runtime's own. The same inputs and noise go to every
configuration; what differs is camera slots, text budget and flow steps.

Also measured, on the deployed shape:
- 5 vs 10 flow steps: the relative difference of the actions (the approximation, not hidden);
- weight storage f32 / f16 / int8 (NNCF): bytes and the actions' relative error against f32.

`precision_table` crosses weight storage with the inference precision hint (f32, bf16, f16) in
one interleaved run: latency, the actions' error against f32 weights at f32 precision, weight
MiB and the compiled model's resident memory. The precision each model actually runs at is read
back from OpenVINO (a CPU without f16 arithmetic runs an f16 hint at f32, and says so).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np

from edge_runtime.policy.pi05.config import SERVING_CONFIGS

DEFAULT_ARCH = "bench"
WEIGHT_CHOICES = ("f32", "f16", "int8")
CACHE = Path(os.environ.get("EDGE_RUNTIME_CACHE", Path.home() / ".cache" / "edge-runtime")) / "pi05-exports"
WARMUP = 3


def _export_dir(config: str, weights: str, seed: int, arch: str) -> Path:
    out = CACHE / f"{arch}-{config}-{weights}-s{seed}"
    manifest = out / "manifest.json"
    preset = SERVING_CONFIGS[config]
    if manifest.is_file():
        m = json.loads(manifest.read_text())
        if (m["shape"]["cameras"], m["shape"]["text_tokens"], m["weights"]) == (
            preset["cameras"],
            preset["text_tokens"],
            weights,
        ) and m.get("source") == {"random_config": arch, "seed": seed}:
            return out
    args = f"export pi05 --random-config {arch} --serving {config} --weights {weights} --seed {seed}"
    cmd = [sys.executable, "-m", "edge_runtime.app.cli", *args.split(), "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"export failed ({' '.join(cmd)}):\n{done.stderr[-2000:]}")
    return out


def _rss_mib() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def _inputs(rt, seed: int, cameras_real: int = 2, text_used: int = 40):
    rng = np.random.default_rng(seed)
    s, sh = rt.spec, rt.shape
    size = s.vision.image_size
    real = rng.uniform(-1, 1, (cameras_real, 3, size, size)).astype(np.float32)
    images = np.concatenate([real, np.full((sh.cameras - cameras_real, 3, size, size), -1.0, np.float32)])
    tokens = np.zeros(sh.text_tokens, np.int64)
    tokens[:text_used] = rng.integers(1, s.vocab_size, text_used)
    noise = rng.standard_normal((sh.chunk_size, s.max_action_dim)).astype(np.float32)
    return images, np.arange(sh.cameras) < cameras_real, tokens, np.arange(sh.text_tokens) < text_used, noise


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def _pct(xs: list[float]) -> dict:
    p50, p99 = np.percentile(xs, (50, 99))
    return {"p50_ms": float(p50), "p99_ms": float(p99)}


def run(
    configs: list[str], n: int, seed: int, device: str, progress, arch: str = DEFAULT_ARCH
) -> tuple[dict, object]:
    from edge_runtime.policy.pi05.runtime import Pi05Runtime

    results, runtimes, inputs, timings = {}, {}, {}, {}
    for config in configs:  # compile one by one, so each one's resident memory is its own
        directory = _export_dir(config, "f32", seed, arch)
        rss0 = _rss_mib()
        rt = Pi05Runtime(directory, device=device, steps=SERVING_CONFIGS[config]["steps"])
        inputs[config] = _inputs(rt, seed)
        for _ in range(WARMUP):
            rt.sample(*inputs[config])
        runtimes[config], timings[config] = rt, []
        results[config] = {
            **SERVING_CONFIGS[config],
            "prefix_len": rt.manifest["prefix_len"],
            "weights_bytes": rt.weight_bytes,
            "kv_cache_bytes": rt.kv_cache_bytes,
            "compiled_rss_mib": round(_rss_mib() - rss0, 1),
            "compile_s": round(rt.compile_s, 2),
        }
    # Interleaved calls: a slow spell of a shared machine hits every configuration alike, so the
    # ratio between them is not an artefact of which one ran first.
    for i in range(n):
        for config in configs:
            timings[config].append(runtimes[config].sample(*inputs[config]).timing)
        progress(i + 1, n, "policy (" + ", ".join(configs) + ")")
    samples = {}
    for config in configs:
        ts = timings[config]
        for k in ("call", "encode", "cache", "loop"):
            results[config][k] = _pct([getattr(t, f"{k}_ms") for t in ts])
        samples[config] = [t.call_ms for t in ts]
    for config in configs[:-1]:
        del runtimes[config]  # only the last configuration stays compiled (for the energy figure)
    last = configs[-1]
    out = {
        "workload": "policy",
        "implementation": f"pi0.5 on OpenVINO, random weights ('{arch}' architecture), {', '.join(configs)}",
        "device": device,
        "n": n,
        "p50_ms": results[last]["call"]["p50_ms"],
        "p99_ms": results[last]["call"]["p99_ms"],
        "configs": results,
        "samples_ms": samples[last],
    }
    if "released" in results and "deployed" in results:
        out["speedup"] = results["released"]["call"]["p50_ms"] / results["deployed"]["call"]["p50_ms"]
    # Numerics with the inference precision pinned to f32 (the CPU default here is bf16).
    pin = None if device.startswith("NPU") else "f32"
    exact = {c: Pi05Runtime(_export_dir(c, "f32", seed, arch), device=device, precision=pin) for c in configs}
    base = exact[last]
    same = _inputs(base, seed)
    out["numerics_precision"] = pin or "device default"
    out["flow_steps"] = {
        "rel_diff_5_vs_10": _rel(base.sample(*same, steps=5).actions, base.sample(*same, steps=10).actions),
        "shape": last,
    }
    if "released" in exact and "deployed" in exact:
        rel, dep = exact["released"], exact["deployed"]
        out["prefix_trimming"] = {
            "rel_diff_deployed_vs_released_same_steps": _rel(
                dep.sample(*_inputs(dep, seed), steps=5).actions,
                rel.sample(*_inputs(rel, seed), steps=5).actions,
            )
        }
    out["weights"] = _weights(last, seed, device, pin, arch)
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rt = runtimes[last]
    return out, lambda: rt.sample(*inputs[last])


def _weights(config: str, seed: int, device: str, precision: str | None, arch: str) -> dict:
    from edge_runtime.policy.pi05.runtime import Pi05Runtime

    steps = SERVING_CONFIGS[config]["steps"]
    out, reference = {}, None
    for w in ("f32", "f16", "int8"):
        rt = Pi05Runtime(_export_dir(config, w, seed, arch), device=device, steps=steps, precision=precision)
        actions = rt.sample(*_inputs(rt, seed)).actions
        reference = actions if reference is None else reference
        out[w] = {"bytes": rt.weight_bytes, "rel_err_vs_f32": _rel(actions, reference)}
        del rt
    out["int8_over_f16_bytes"] = out["int8"]["bytes"] / out["f16"]["bytes"]
    return out


def markdown(r: dict) -> str:
    rows = [
        "| config | cameras | text | prefix | steps | call p50/p99 (ms) | encode | cache | loop "
        "| weights (MiB) | K/V (MiB) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, c in r["configs"].items():
        rows.append(
            f"| {name} | {c['cameras']} | {c['text_tokens']} | {c['prefix_len']} | {c['steps']} | "
            f"{c['call']['p50_ms']:.1f} / {c['call']['p99_ms']:.1f} | {c['encode']['p50_ms']:.1f} | "
            f"{c['cache']['p50_ms']:.1f} | {c['loop']['p50_ms']:.1f} | {c['weights_bytes'] / 2**20:.1f} | "
            f"{c['kv_cache_bytes'] / 2**20:.2f} |"
        )
    if "speedup" in r:
        rows.append(f"\nspeedup (released p50 / deployed p50, same run): **{r['speedup']:.2f}x**")
    rows.append(
        f"\n5 vs 10 flow steps, actions' max relative difference: {r['flow_steps']['rel_diff_5_vs_10']:.3g}"
    )
    if "prefix_trimming" in r:
        rows.append(
            "deployed vs released shape at the same steps: "
            f"{r['prefix_trimming']['rel_diff_deployed_vs_released_same_steps']:.3g}"
            " (masked slots and padding)"
        )
    w = r["weights"]
    rows.append(
        "\nweights: "
        + ", ".join(
            f"{k} {w[k]['bytes'] / 2**20:.1f} MiB (rel. err {w[k]['rel_err_vs_f32']:.2g})"
            for k in ("f32", "f16", "int8")
        )
        + f"; int8/f16 = {w['int8_over_f16_bytes']:.2f}"
    )
    rows.append(f"process peak RSS: {r['peak_rss_mib']:.0f} MiB")
    return "\n".join(rows)


PRECISIONS = ("f32", "bf16", "f16")


def _type_name(t) -> str:
    """OpenVINO's element type as its short name (f32, bf16, f16)."""
    return t.get_type_name() if hasattr(t, "get_type_name") else str(t)


def precision_table(
    config: str,
    weights: list[str],
    precisions: list[str],
    n: int,
    seed: int,
    device: str,
    progress,
    arch: str = DEFAULT_ARCH,
) -> dict:
    """Every (weights, precision) pair on one serving shape, timed interleaved."""
    from edge_runtime.policy.pi05.runtime import Pi05Runtime

    steps = SERVING_CONFIGS[config]["steps"]
    f32_dir = _export_dir(config, "f32", seed, arch)
    reference_rt = Pi05Runtime(f32_dir, device=device, steps=steps, precision="f32")
    same = _inputs(reference_rt, seed)
    reference = reference_rt.sample(*same).actions
    del reference_rt
    pairs = [(w, p) for w in weights for p in precisions]
    runtimes, rows = {}, {}
    for w, p in pairs:
        rss0 = _rss_mib()
        rt = Pi05Runtime(_export_dir(config, w, seed, arch), device=device, steps=steps, precision=p)
        actual = {_type_name(c.get_property("INFERENCE_PRECISION_HINT")) for c in rt.compiled.values()}
        for _ in range(WARMUP):
            actions = rt.sample(*same).actions
        runtimes[(w, p)] = rt
        rows[(w, p)] = {
            "weights": w,
            "precision": p,
            "runs_at": ", ".join(sorted(actual)),
            "weights_mib": rt.weight_bytes / 2**20,
            "compiled_rss_mib": round(_rss_mib() - rss0, 1),
            "rel_err_vs_f32": _rel(actions, reference),
            "calls": [],
        }
    for i in range(n):
        for pair in pairs:
            rows[pair]["calls"].append(runtimes[pair].sample(*same).timing.call_ms)
        progress(i + 1, n, f"policy ({len(pairs)} weight x precision pairs)")
    for row in rows.values():
        row.update(_pct(row.pop("calls")))
    best = min(rows.values(), key=lambda r: r["p50_ms"])
    return {
        "config": config,
        "arch": arch,
        "device": device,
        "n": n,
        "rows": list(rows.values()),
        "fastest": f"{best['weights']} weights at {best['precision']}",
    }


def precision_markdown(t: dict) -> str:
    rows = [
        f"pi0.5 '{t['arch']}' architecture, {t['config']} shape, {t['device']}, n = {t['n']} calls each "
        "(interleaved); error: max |a - a_ref| / max |a_ref| against f32 weights at f32.",
        "",
        "| weights | precision hint | runs at | call p50 (ms) | call p99 (ms) | error vs f32 | weights (MiB) "
        "| compiled RSS (MiB) |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in t["rows"]:
        rows.append(
            f"| {r['weights']} | {r['precision']} | {r['runs_at']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | "
            f"{r['rel_err_vs_f32']:.2g} | {r['weights_mib']:.1f} | {r['compiled_rss_mib']:.0f} |"
        )
    rows.append(f"\nfastest: {t['fastest']}")
    return "\n".join(rows)
