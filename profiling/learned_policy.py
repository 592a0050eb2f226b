"""`evaluate --policy lerobot:DIR`: the benchmark driven by a lerobot checkpoint instead of the
scripted sweep.

The checkpoint runs as `edge-runtime run` runs a `kind: lerobot` policy: lerobot's own
`PolicyServer` on loopback, started by the worker that needs it (one per benchmark worker: a
server serves one client), spoken to with the runtime's lerobot client, every action through the
shield. Off the clock the loop waits for each chunk it asks for, so an episode's outcome does not
depend on how fast the server answers on this machine; the client's timeouts are set to match.
A goal-conditioned checkpoint (`scripts/train_sim_policy.py`) is given each episode's goal.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

from edge_runtime.device_map import Cadence, DeviceMap, WorkloadSpec
from edge_runtime.device_sections import PolicyOptions
from edge_runtime.policy.lerobot_async import ObservationLayout

OFF_CLOCK_MS = 120_000  # a chunk's timeout and staleness off the clock (the loop's own wait)


@dataclass(frozen=True)
class PolicyChoice:
    """What drives the benchmark's arm: the scripted sweep (no checkpoint) or a lerobot checkpoint,
    served with `python` (an interpreter with lerobot 0.6; None: this one)."""

    checkpoint: Path | None = None
    python: str | None = None
    policy_type: str = "act"  # the checkpoint's `type` and chunk length (its config.json)
    actions: int = 50

    @classmethod
    def parse(cls, text: str, python: str | None = None) -> PolicyChoice:
        """`--policy`: `scripted` or `lerobot:DIR`. ValueError says what is wrong with it."""
        if text == "scripted":
            if python is not None:
                raise ValueError("--policy-python is for --policy lerobot:DIR")
            return cls()
        kind, _, where = text.partition(":")
        if kind != "lerobot" or not where:
            raise ValueError(f"--policy {text!r}: use scripted or lerobot:DIR (a lerobot checkpoint)")
        path = Path(where).expanduser().resolve()
        ObservationLayout.of_checkpoint(path)  # its config.json readable, its layout one we send
        config = json.loads((path / "config.json").read_text())
        actions = int(config.get("n_action_steps") or config.get("chunk_size") or 50)
        return cls(path, python, str(config.get("type", "act")), actions)

    @property
    def learned(self) -> bool:
        return self.checkpoint is not None

    def describe(self) -> str:
        return "scripted" if self.checkpoint is None else f"lerobot:{self.checkpoint}"


def with_policy(dmap: DeviceMap, choice: PolicyChoice, task: str = "reach the goal") -> DeviceMap:
    """The device map with its policy workload made `kind: lerobot` for the checkpoint (its type
    and chunk length as `PolicyChoice.parse` read them)."""
    assert choice.checkpoint is not None
    old = dmap.workloads.get("policy")
    options = PolicyOptions.model_validate(
        (old.options.model_dump() if old is not None else {})
        | {
            "kind": "lerobot",
            "policy_type": choice.policy_type,
            "pretrained": str(choice.checkpoint),
            "task": dmap.policy_options.task or task,
            "actions_per_chunk": choice.actions,
            "timeout_ms": OFF_CLOCK_MS,
            "staleness_ms": OFF_CLOCK_MS,
            "python": choice.python,
        }
    )
    spec = (
        replace(old, options=options, cadence=Cadence("chunk"))
        if old is not None
        else WorkloadSpec("policy", "CPU", Cadence("chunk"), options=options)
    )
    return replace(dmap, workloads={**dmap.workloads, "policy": spec})


def learned_driver(dmap: DeviceMap, choice: PolicyChoice):
    """A `SimEpisodeDriver` whose episodes the checkpoint drives (its server started now, on
    loopback, and stopped when this process ends). HardwareUnavailable says why it cannot."""
    from edge_runtime.app.run_models import RunModels
    from edge_runtime.bench.scenes import probe_shield
    from edge_runtime.loop.episode import SimEpisodeDriver
    from edge_runtime.telemetry import Telemetry

    dmap = with_policy(dmap, choice)
    telemetry = Telemetry()
    models = RunModels(dmap, telemetry)
    models.load_policy()
    kin = probe_shield().kin
    # the factory holds the models, and with them the server, for as long as the driver lives
    return SimEpisodeDriver(
        dmap,
        telemetry,
        realtime=False,
        policy_factory=partial(models.episode_policy, (kin.lower, kin.upper)),
        policy_takes_goal=models.takes_goal,
    )
