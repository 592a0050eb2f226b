"""What a chunked policy returns: the actions and where the call's time went.

Every policy the scheduler drives is `policy(observation) -> PolicyChunk`. A VLA splits its call
into prefix encoding, cache construction and the flow loop; a scripted policy has only the call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PolicyTiming:
    call_ms: float
    encode_ms: float | None = None
    cache_ms: float | None = None
    loop_ms: float | None = None
    steps: int | None = None
    send_ms: float | None = None  # a remote policy: sending the observation (the network, mostly)
    server_ms: float | None = None  # a remote policy: waiting for the chunk (server compute + reply)
    guide_ms: float | None = None  # pi0.5 with guidance: the projections inside the flow loop

    def parts(self) -> dict[str, float]:
        """The measured parts, by telemetry name (policy_encode, ...)."""
        named = {
            "encode": self.encode_ms,
            "cache": self.cache_ms,
            "loop": self.loop_ms,
            "send": self.send_ms,
            "server": self.server_ms,
            "guide": self.guide_ms,
        }
        return {f"policy_{k}": v for k, v in named.items() if v is not None}


@dataclass(frozen=True)
class PolicyChunk:
    actions: np.ndarray  # (chunk, n) targets
    timing: PolicyTiming
    # What the policy itself asked for, when a chunk pass changed `actions`: stall detection
    # compares progress with the intent, since a corrected plan may ask for no progress at all.
    intent: np.ndarray | None = None
    # The chunk pass predicts a stall: its corrected plan makes less than the recovery's
    # progress_min of the progress the intent asks for, so the detour can start now.
    blocked: bool = False
