"""The dashboard's camera panel: the frame the hazard tracker last read, with the hazard estimate
and the arm's guard ellipsoids projected on it, as a JPEG.

The loop only hands over references (`offer`, at each hazard measurement: a few Hz); drawing and
encoding happen in the server's threads, on request, once per offered frame.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..perception.geometry import project_ellipsoid
from ..shield.guard_poser import GuardPoser

if TYPE_CHECKING:
    from hardware.camera import RGBDFrame

# Colours none of the simulated objects has (the hazard is red, the goal marker green, the arm yellow).
HAZARD_RGB = (255, 0, 220)  # magenta
UNCERTAIN_RGB = (255, 255, 255)  # white: an estimate too uncertain to move by, the arm holds
GUARD_RGB = (0, 200, 255)  # cyan


@dataclass(frozen=True)
class SceneOffer:
    step: int
    frame: RGBDFrame
    q: np.ndarray
    estimates: tuple  # HazardEstimate per hazard, as the loop held them at `step`


@dataclass(frozen=True)
class SceneImage:
    jpeg: bytes
    step: int
    frame_timestamp: float
    hazards: int  # hazard outlines drawn
    guards: int  # guard outlines drawn


class SceneView:
    """What the camera panel shows. `bind` per episode (where frames come from, the guards' poser),
    `offer` from the loop, `image` from the server."""

    def __init__(self, quality: int = 75) -> None:
        self.quality = int(quality)
        self._frames: Callable[[], RGBDFrame | None] | None = None
        self._poser: GuardPoser | None = None
        self._offer: SceneOffer | None = None
        self._image: tuple[SceneOffer, SceneImage] | None = None  # (the offer it was drawn from, image)
        self._lock = threading.Lock()  # the poser's MjData and the cache, across server threads
        self._posers: dict[int, GuardPoser] = {}  # per shield (a run keeps its shields)

    def bind(self, frames: Callable[[], RGBDFrame | None] | None, poser: GuardPoser | None) -> None:
        """An episode starts: `frames()` returns the frame its hazard workload read last (None
        before the first one, or when the hazard is not tracked on a camera)."""
        self._frames, self._poser, self._offer = frames, poser, None

    def bind_episode(self, source, shield) -> None:
        """`bind` for an episode's hazard workload and shield: a flow source (or a set of them)
        shows the frames it measures; any other source (the simulator's oracle) shows none."""
        from ..loop.hazard_set import HazardSet
        from ..loop.hazard_sources import FlowSource

        frames = None
        if isinstance(source, FlowSource | HazardSet):
            frames = lambda: source.last_frame  # noqa: E731
        poser = None
        if shield is not None:
            poser = self._posers.get(id(shield))
            if poser is None:
                poser = self._posers[id(shield)] = GuardPoser.of(shield)
        with self._lock:
            self.bind(frames, poser)

    def offer(self, step: int, q: np.ndarray, estimates: Sequence) -> None:
        """The loop measured the hazard at `step` (loop thread: references and a copy of q only)."""
        frames = self._frames
        frame = frames() if frames is not None else None
        if frame is not None:
            self._offer = SceneOffer(step, frame, np.array(q, dtype=float), tuple(estimates))

    def image(self) -> SceneImage | None:
        """The latest offered frame with the outlines drawn on it, JPEG; None before any offer."""
        offer = self._offer
        if offer is None:
            return None
        with self._lock:
            if self._image is not None and self._image[0] is offer:
                return self._image[1]
            rgb = np.ascontiguousarray(offer.frame.color).copy()
            intr, ext = offer.frame.intrinsics, offer.frame.extrinsics
            hazards = guards = 0
            for est in offer.estimates:
                ell = est.ellipsoid
                color = UNCERTAIN_RGB if est.too_uncertain else HAZARD_RGB
                # the outline the shield keeps the guards out of: each semi-axis grown by the radius
                grown = project_ellipsoid(ell.center, ell.rotation, ell.semi_axes + est.radius, intr, ext)
                hazards += _draw(rgb, grown, color, 2)
                if est.radius > 0:
                    _draw(
                        rgb, project_ellipsoid(ell.center, ell.rotation, ell.semi_axes, intr, ext), color, 1
                    )
            if self._poser is not None:
                for center, rot, axes in self._poser.poses(offer.q):
                    guards += _draw(rgb, project_ellipsoid(center, rot, axes, intr, ext), GUARD_RGB, 1)
            ok, buf = cv2.imencode(
                ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.quality]
            )
            if not ok:
                raise RuntimeError("JPEG encoding of the camera frame failed")
            image = SceneImage(buf.tobytes(), offer.step, float(offer.frame.timestamp), hazards, guards)
            self._image = (offer, image)
            return image


def _draw(rgb: np.ndarray, outline, color: tuple[int, int, int], thickness: int) -> int:
    """Draw one projected outline; 1 if drawn, 0 if it was behind the camera or off the image."""
    if outline is None:
        return 0
    (u, v), (a, b), angle = outline
    h, w = rgb.shape[:2]
    if not (-a < u < w + a and -a < v < h + a) or max(a, b) > 8 * max(w, h):
        return 0
    cv2.ellipse(
        rgb, (round(u * 16), round(v * 16)), (round(a * 16), round(b * 16)), angle, 0, 360,
        color, thickness, cv2.LINE_AA, 4,
    )  # fmt: skip
    return 1
