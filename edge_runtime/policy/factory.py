"""One place that turns a run's loaded policy into an episode's, the same on the simulated and
the real rig (each hands its cameras to the policy in every `Observation`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .lerobot_async import LerobotAsyncClient
    from .observation import Policy
    from .pi05.runtime import Pi05Runtime


def episode_policy(
    task: str | None,
    joint_limits: tuple[np.ndarray, np.ndarray],
    pi05: Pi05Runtime | None = None,
    remote: LerobotAsyncClient | None = None,
    goal: np.ndarray | None = None,
) -> Policy:
    """The policy server's client when the run has one (its policy elsewhere, the shield here),
    else pi0.5 on this machine. A run that loaded neither has no learned policy to give.
    `goal`: the episode's goal joints where the rig knows them (a goal-conditioned checkpoint's
    input; a simulated episode has one)."""
    if remote is not None:
        from .lerobot_async import LerobotAsyncPolicy

        if task is None:
            raise ValueError("a policy server's policy needs workloads.policy.options.task")
        return LerobotAsyncPolicy(remote, task, goal=goal)
    if pi05 is not None:
        from .pi05.joint_policy import Pi05JointPolicy

        if task is None:
            raise ValueError("pi0.5 needs workloads.policy.options.task")
        return Pi05JointPolicy(pi05, task, joint_limits)
    raise ValueError("no learned policy loaded (pi0.5 not compiled, no policy server)")
