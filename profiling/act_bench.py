"""`profile --workload policy --policy act --act-export DIR[,DIR...]`: exported ACT graphs on a device.

Each export directory (one per weight precision, from `edge-runtime export act --weights ...`) is
compiled on the device at each inference precision it supports (f32, and bf16/f16 where the
device has it) and timed on one synthetic SO-101 observation per call: back to back and paced at
the control period (the idle gap costs cache state). A device or precision the machine does not
have is a row that says so, not a figure.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def _p(values: list[float]) -> dict:
    a = np.asarray(values, dtype=float)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


def _time(runtime, state, frames, calls: int, pause_s: float) -> list[float]:
    runtime.predict(state, frames)  # the first call pays for the compiled graph's setup
    out = []
    for _ in range(calls):
        if pause_s:
            time.sleep(pause_s)
        t0 = time.perf_counter()
        runtime.predict(state, frames)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def run(exports: list[Path], calls: int, seed: int, device: str, progress, period_s: float = 0.05):
    import openvino as ov

    from edge_runtime.policy.act.runtime import ActRuntime

    core = ov.Core()
    have = core.available_devices
    hw = device.upper()
    rng = np.random.default_rng(seed)
    rows, samples = [], []
    for export in exports:
        for precision in ("f32", "bf16", "f16"):
            row = {"export": str(export), "device": hw, "inference_precision": precision}
            if hw not in have:
                rows.append(
                    {**row, "unavailable": f"OpenVINO sees no {hw} here (devices: {', '.join(have)})"}
                )
                continue
            caps = core.get_property(hw, "OPTIMIZATION_CAPABILITIES")
            wanted = {"f32": "FP32", "bf16": "BF16", "f16": "FP16"}[precision]
            if wanted not in caps:
                rows.append({**row, "unavailable": f"{hw} has no {wanted} ({', '.join(caps)})"})
                continue
            rt = ActRuntime(export, hw, {"INFERENCE_PRECISION_HINT": precision})
            state = rng.normal(0, 20, int(rt.manifest["state_dim"])).astype(np.float32)
            frames = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in rt.images]
            back = _time(rt, state, frames, calls, 0.0)
            paced = _time(rt, state, frames, calls, period_s)
            samples.append(back)
            rows.append(
                {
                    **row,
                    "weights": rt.manifest["precision"],
                    "bin_mib": rt.manifest["bin_bytes"] / 2**20,
                    "chunk_size": rt.chunk_size,
                    **_p(back),
                    "paced": _p(paced),
                    "n": calls,
                }
            )
            progress(len(rows), 3 * len(exports), "policy (act)")
    timed = [r for r in rows if "p50_ms" in r]
    if not timed:
        raise RuntimeError(rows[0]["unavailable"] if rows else "no export given")
    first = timed[0]
    result = {
        "implementation": f"ACT on OpenVINO ({len(exports)} exports, {first['chunk_size']} actions a chunk)",
        "device": hw,
        "n": first["n"],
        "p50_ms": first["p50_ms"],
        "p99_ms": first["p99_ms"],
        "paced": first["paced"],
        "samples_ms": samples[0],  # the first timed row's, for the histogram
        "act": rows,
    }
    return result, lambda: None


def markdown(result: dict) -> str:
    out = [
        "ACT on OpenVINO, one call per chunk (the graph includes lerobot's normalization); "
        "paced: a 50 ms sleep before each call.",
        "",
        "| weights | inference precision | device | .bin (MiB) | p50 (ms) | p99 (ms) "
        "| paced p50 (ms) | paced p99 (ms) | n |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["act"]:
        if "unavailable" in r:
            name = Path(r["export"]).name
            out.append(f"| {name} | {r['inference_precision']} | {r['device']} | - | {r['unavailable']} ||||")
            continue
        out.append(
            f"| {r['weights']} | {r['inference_precision']} | {r['device']} | {r['bin_mib']:.1f} | "
            f"{r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['paced']['p50_ms']:.2f} | "
            f"{r['paced']['p99_ms']:.2f} | {r['n']} |"
        )
    return "\n".join(out)
