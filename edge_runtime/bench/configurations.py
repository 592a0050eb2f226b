"""The benchmark's configurations: `unshielded`, `deployed` and the ablations between them, each a
hazard source plus shield options (`loop.episode_config.EpisodeConfig`)."""

from __future__ import annotations

from dataclasses import replace

from ..device_map import DeviceMap
from ..loop.episode_config import EpisodeConfig, deployed_config
from ..shield.guards import SO101_DEFAULT_GUARDS, SO101_EE_GUARDS


def benchmark_configs(dmap: DeviceMap) -> dict[str, EpisodeConfig]:
    five, ee = SO101_DEFAULT_GUARDS, SO101_EE_GUARDS
    deployed = deployed_config(dmap)
    configs = [
        EpisodeConfig("unshielded", None),
        EpisodeConfig("ee-oracle", "oracle", ee),
        EpisodeConfig("multilink-oracle", "oracle", five),
        EpisodeConfig("multilink-oracle-recovery", "oracle", dmap.shield.guards, recovery=True),
        EpisodeConfig("multilink-frozen", "frozen", five),
        EpisodeConfig("multilink-fit", "fit", five),
        EpisodeConfig("multilink-flow", "flow", five),
        EpisodeConfig("multilink-flow-velocity", "flow", five, hazard_velocity=True),
        EpisodeConfig("ee-flow", "flow", ee),
        deployed,
        replace(deployed, name="deployed-chunk", chunk_pass=True),
        replace(deployed, name="deployed-detour", planner=False, chunk_pass=False),
        replace(deployed, name="deployed-planner", planner=True, chunk_pass=False),
        replace(deployed, name="deployed-chunk-planner", planner=True, chunk_pass=True),
        EpisodeConfig(
            "oracle-chunk",
            "oracle",
            dmap.shield.guards,
            dmap.shield.hazard_velocity,
            recovery=True,
            chunk_pass=True,
        ),
    ]
    return {c.name: c for c in configs}
