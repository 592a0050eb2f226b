"""One place that turns a run's loaded policy into an episode's: the same for the simulated and
the real rig, which differ only in where the policy's images come from (`ImageFeed`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .chunk import PolicyChunk
    from .lerobot_async import LerobotAsyncClient
    from .pi05.runtime import Pi05Runtime


@dataclass(frozen=True)
class ImageFeed:
    """Where a learned policy's images come from during an episode: `latest()` the external
    camera's newest color frame, `images()` every camera the policy takes (external first)."""

    latest: Callable[[], np.ndarray]
    images: Callable[[], list[np.ndarray]]


def episode_policy(
    task: str | None,
    joint_limits: tuple[np.ndarray, np.ndarray],
    feed: ImageFeed,
    pi05: Pi05Runtime | None = None,
    remote: LerobotAsyncClient | None = None,
) -> Callable[[np.ndarray], PolicyChunk | np.ndarray]:
    """The policy server's client when the run has one (its policy elsewhere, the shield here),
    else pi0.5 on this machine. A run that loaded neither has no learned policy to give."""
    if remote is not None:
        from .lerobot_async import LerobotAsyncPolicy

        if task is None:
            raise ValueError("a policy server's policy needs workloads.policy.options.task")
        return LerobotAsyncPolicy(remote, task, feed.latest)
    if pi05 is not None:
        from .pi05.joint_policy import Pi05JointPolicy

        if task is None:
            raise ValueError("pi0.5 needs workloads.policy.options.task")
        return Pi05JointPolicy(pi05, task, feed.images, joint_limits)
    raise ValueError("no learned policy loaded (pi0.5 not compiled, no policy server)")
