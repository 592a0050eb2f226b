"""Benchmark work units on the one episode driver (`edge_runtime.loop.episode`): no loop of its own.

A unit is one episode key under one condition: the feasibility search runs once, then every
configuration runs the same episode through `SimEpisodeDriver`, off the clock, exactly as
`edge-runtime run --no-realtime` would.
"""

from __future__ import annotations

import gc
import json
from pathlib import Path

from edge_runtime.bench.configurations import benchmark_configs
from edge_runtime.bench.feasibility import find_path
from edge_runtime.bench.scenes import make_episode
from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.loop.episode import EpisodeOutcome, SimEpisodeDriver
from hardware.sim.motion import SPEED

from .learned_policy import PolicyChoice, learned_driver

__all__ = ["CONFIGS", "EpisodeOutcome", "run_episode", "run_scene_condition"]

DEFAULT_MAP = DEVICE_MAPS_DIR / "sim.yaml"
CONFIGS = tuple(benchmark_configs(load_device_map(DEFAULT_MAP)))
_DRIVERS: dict[str, SimEpisodeDriver] = {}


def driver(device_map: str | Path | None = None, policy: PolicyChoice | None = None) -> SimEpisodeDriver:
    """One driver per worker process, device map and policy (its shields are built once, a
    checkpoint's server started once)."""
    path = str(device_map or DEFAULT_MAP)
    policy = policy or PolicyChoice()
    key = f"{path}|{policy.describe()}"
    if key not in _DRIVERS:
        dmap = load_device_map(path)
        _DRIVERS[key] = (
            learned_driver(dmap, policy) if policy.learned else SimEpisodeDriver(dmap, realtime=False)
        )
    return _DRIVERS[key]


def run_episode(
    seed: int,
    key: int,
    condition: str,
    config: str,
    keep_log: bool = False,
    record: Path | None = None,
    device_map: str | Path | None = None,
    speed: float = SPEED,
    hazards: int = 1,
    policy: PolicyChoice | None = None,
) -> EpisodeOutcome:
    """One episode under one configuration; `record`: write it to this rerun `.rrd` file;
    `device_map`: the shield, uncertainty, recovery and chunk-pass options (default sim.yaml);
    `speed`: the hazard's commanded speed (m/s); `hazards`: 2 adds a still hazard to the scene;
    `policy`: what drives the arm (default: the scripted sweep)."""
    drv = driver(device_map, policy)
    configs = benchmark_configs(drv.dmap)
    if config not in configs:
        raise ValueError(f"unknown configuration {config!r}; choose from {', '.join(configs)}")
    ep = make_episode(seed, key, speed, hazards)
    if record is None:
        return drv.run(ep, condition, configs[config], keep_log=keep_log)
    from edge_runtime.app.recording import EpisodeRecorder

    with EpisodeRecorder(record, frame_every=drv.dmap.flow_stride) as recorder:
        return drv.run(ep, condition, configs[config], keep_log=keep_log, recorder=recorder, index=key)


def run_scene_condition(task: tuple) -> tuple[dict, list[EpisodeOutcome]]:
    seed, key, condition, speed, configs, log_dir, record_dir, device_map, *rest = task
    hazards = rest[0] if rest else 1
    policy = rest[1] if len(rest) > 1 else None
    driver(device_map, policy)  # first: a policy server that cannot start fails the unit at once
    ep = make_episode(seed, key, speed, hazards)
    flags = find_path(ep, condition).to_dict()  # searched at this speed
    outcomes = []
    tag = f"{condition}_{key:04d}" if speed == SPEED else f"{condition}_{speed:g}mps_{key:04d}"
    tag = tag if hazards == 1 else f"{hazards}hz_{tag}"
    for name in configs:
        record = None if record_dir is None else Path(record_dir) / f"{name}_{tag}.rrd"
        r = run_episode(
            seed,
            key,
            condition,
            name,
            keep_log=log_dir is not None,
            record=record,
            device_map=device_map,
            speed=speed,
            hazards=hazards,
            policy=policy,
        )
        if log_dir is not None:
            path = Path(log_dir) / f"{name}_{tag}.json"
            path.write_text(
                json.dumps({"key": key, "condition": condition, "speed": speed, "config": name, **r.log})
            )
            r.log = {}
        outcomes.append(r)
    gc.collect()  # worlds, cameras and loops refer to each other: free them between units
    return flags, outcomes
