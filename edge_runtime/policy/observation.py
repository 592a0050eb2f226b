"""What every policy is asked with, and what it answers.

`Policy(observation) -> PolicyChunk`: the observation carries the joint positions measured at the
step the chunk is asked at and the rig's cameras (`ImageFeed`). The images are read by the policy,
on the policy worker's thread, and only by a policy that takes them: the loop asks for chunks on
its own 20 Hz thread, where a frame read (a render, in simulation off the clock) has no place.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from .chunk import PolicyChunk


@dataclass(frozen=True)
class ImageFeed:
    """The rig's cameras for a policy: `latest()` the external camera's newest color frame,
    `images()` every camera the policy takes (external first)."""

    latest: Callable[[], np.ndarray]
    images: Callable[[], list[np.ndarray]]


@dataclass(frozen=True)
class Observation:
    """Joint positions (rad, the arm's order) at the step asked at; the cameras, where the rig
    has them (None: a policy that needs images cannot run, and says so)."""

    q: np.ndarray
    cameras: ImageFeed | None = None

    def feed(self) -> ImageFeed:
        if self.cameras is None:
            raise RuntimeError("no camera for the policy on this rig (or reset perception failed)")
        return self.cameras


class Policy(Protocol):
    def __call__(self, observation: Observation) -> PolicyChunk | np.ndarray: ...
