"""`profile --workload policy --policy remote`: a lerobot PolicyServer's chunks, as the loop gets them.

Each call is one `LerobotAsyncPolicy` call, the runtime's own, on a synthetic SO-101 observation
(joint state and a camera frame of the configured size). Per call it splits the round trip into:
- send: pickling the observation and `SendObservations` (mostly the network, upstream);
- server: `GetActions`, the server's compute plus the reply coming back.
Staleness is how old a chunk is when it lands: its round trip, and the control steps that passed
meanwhile (the entries of the chunk the loop skips). Calls are paced at the control period, as the
loop's worker would request them when each chunk runs out.
"""

from __future__ import annotations

import math
import time

import numpy as np


def _p(values: list[float]) -> dict:
    a = np.asarray(values, dtype=float)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


def run(
    server: str,
    policy_type: str,
    pretrained: str,
    calls: int,
    seed: int,
    progress,
    actions_per_chunk: int = 50,
    image_hw: tuple[int, int] = (480, 640),
    period_s: float = 0.05,
    server_device: str = "cpu",
) -> tuple[dict, object]:
    from edge_runtime.policy.lerobot_async import LerobotAsyncClient, LerobotAsyncPolicy, RemotePolicyOptions
    from edge_runtime.policy.observation import ImageFeed, Observation

    opts = RemotePolicyOptions(
        server,
        policy_type,
        pretrained,
        actions_per_chunk,
        server_device,
        timeout_ms=30_000,
        staleness_ms=30_000,
    )
    client = LerobotAsyncClient(opts, (*image_hw, 3))
    t0 = time.perf_counter()
    client.connect(timeout_s=10.0)
    connect_ms = (time.perf_counter() - t0) * 1e3
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 255, (*image_hw, 3), dtype=np.uint8)
    policy = LerobotAsyncPolicy(client, "move past the object")
    cameras = ImageFeed(lambda: frame, lambda: [frame])
    q = np.zeros(5)
    policy(Observation(q, cameras))  # the first call warms the server's policy
    total, send, wait, steps = [], [], [], []
    for i in range(calls):
        q = rng.uniform(-0.5, 0.5, 5)
        chunk = policy(Observation(q, cameras))
        total.append(chunk.timing.call_ms)
        send.append(chunk.timing.send_ms)
        wait.append(chunk.timing.server_ms)
        steps.append(math.ceil(chunk.timing.call_ms / (1e3 * period_s)))
        progress(i + 1, calls, "policy (remote)")
        time.sleep(period_s)
    client.close()
    result = {
        "implementation": f"lerobot PolicyServer at {server} ({policy_type}, {actions_per_chunk} a chunk)",
        "device": f"remote ({server_device})",
        "n": calls,
        **_p(total),
        "samples_ms": total,
        "send": _p(send),
        "server": _p(wait),
        "staleness": {
            **_p(total),
            "steps_p50": float(np.percentile(steps, 50)),
            "steps_p99": float(np.percentile(steps, 99)),
        },
        "connect_ms": connect_ms,
        "actions_per_chunk": actions_per_chunk,
        "image": list(image_hw),
    }
    return result, lambda: policy(Observation(q, cameras))


def markdown(r: dict) -> str:
    return "\n".join(
        [
            "| remote policy | p50 (ms) | p99 (ms) |",
            "|---|---:|---:|",
            f"| round trip | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} |",
            f"| send (observation upstream) | {r['send']['p50_ms']:.2f} | {r['send']['p99_ms']:.2f} |",
            f"| server (compute + reply) | {r['server']['p50_ms']:.2f} | {r['server']['p99_ms']:.2f} |",
            f"| staleness at arrival, control steps | {r['staleness']['steps_p50']:.0f} | "
            f"{r['staleness']['steps_p99']:.0f} |",
            "",
            f"{r['n']} calls paced at the control period; handshake and policy load "
            f"{r['connect_ms']:.0f} ms.",
        ]
    )
