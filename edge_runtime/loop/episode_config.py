"""What an episode runs: a hazard source plus shield options. `deployed` is exactly what the
device map's `edge-runtime run` does; the benchmark's other configurations
(`bench.configurations`) take parts of it away to measure what each part buys."""

from __future__ import annotations

from dataclasses import dataclass

from ..device_map import DeviceMap
from ..shield.guards import SO101_DEFAULT_GUARDS

HAZARD_SOURCES = ("oracle", "frozen", "fit", "flow")


@dataclass(frozen=True)
class EpisodeConfig:
    """A hazard source plus shield options (hazard None: unshielded)."""

    name: str
    hazard: str | None
    guards: tuple[str, ...] = SO101_DEFAULT_GUARDS
    hazard_velocity: bool = False
    uncertainty: bool = False
    recovery: bool = False
    chunk_pass: bool = False  # correct each chunk against the predicted hazard (shield/chunk_pass.py)
    planner: bool = False  # the stall recovery plans its way around (loop/planner.py)

    def __post_init__(self) -> None:
        if self.hazard is not None and self.hazard not in HAZARD_SOURCES:
            raise ValueError(f"hazard source {self.hazard!r} unknown; choose one of {HAZARD_SOURCES}")


def deployed_config(dmap: DeviceMap) -> EpisodeConfig:
    """What `edge-runtime run` does with this device map: fit + flow and its shield options."""
    return EpisodeConfig(
        "deployed",
        "flow",
        dmap.shield.guards,
        dmap.shield.hazard_velocity,
        dmap.uncertainty.enabled,
        dmap.recovery.enabled,
        dmap.chunk_pass.enabled,
        dmap.recovery.enabled and dmap.planner.enabled,
    )
