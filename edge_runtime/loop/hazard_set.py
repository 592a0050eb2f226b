"""Several hazards as one workload: `HazardSet`, its sources sharing one camera read per update."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

from .hazard_estimate import HazardEstimate
from .hazard_sources import FlowSource

if TYPE_CHECKING:
    from hardware.camera import RGBDFrame


@runtime_checkable
class FrameMeasured(Protocol):
    """A source that can measure a frame it is handed (so that several share one camera read)."""

    camera: object

    def measure(self, frame) -> HazardEstimate | None: ...


class HazardSet:
    """Several hazards' sources as one workload: a list with one estimate per hazard (None where
    that hazard has no new measurement). Flow sources on the same camera share one frame per call:
    a frame costs a read (a render, in simulation), and every tracker must see the same instant."""

    def __init__(self, sources: list, camera=None) -> None:
        if not sources:
            raise ValueError("a HazardSet needs at least one source")
        self.sources, self.camera = list(sources), camera
        self.last_frame: RGBDFrame | None = None  # the newest frame of `camera` its sources measured
        self.stride = min(s.stride for s in self.sources)
        # which sources measure a frame of this camera: decided once, not on the 20 Hz path
        self._framed = [
            camera is not None and isinstance(s, FrameMeasured) and s.camera is camera for s in self.sources
        ]

    def __len__(self) -> int:
        return len(self.sources)

    def close(self) -> None:
        for s in self.sources:
            if isinstance(s, FlowSource):
                s.close()

    def __call__(self) -> list[HazardEstimate | None]:
        frame = None
        out = []
        for s, framed in zip(self.sources, self._framed, strict=True):
            if framed:
                if frame is None:
                    frame = self.last_frame = self.camera.read()
                out.append(s.measure(frame))
            else:
                out.append(s())
        return out
