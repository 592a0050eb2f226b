"""Open-vocabulary detector interface: image + phrase -> scored boxes.

Backends: Grounding DINO on OpenVINO (`grounding_dino.py`), and `SegmentationOracleDetector`, for
the simulator only: boxes from the segmentation render of the hazard's geoms, labelled as oracle
boxes so that no figure passes them off as a detector's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Detection:
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 (pixels, x1/y1 exclusive)
    score: float
    label: str


class Detector(Protocol):
    name: str

    def detect(self, image: np.ndarray, phrase: str) -> list[Detection]: ...


class SegmentationOracleDetector:
    """Boxes of the pixels whose geom id belongs to the hazard (simulator ground truth)."""

    name = "oracle-segmentation (simulator ground truth, not a detector)"

    def __init__(self, segmentation_source, geom_ids, min_pixels: int = 20) -> None:
        self.segmentation_source = segmentation_source
        self.geom_ids = np.asarray(sorted(geom_ids))
        self.min_pixels = min_pixels

    def detect(self, image: np.ndarray, phrase: str) -> list[Detection]:
        seg = self.segmentation_source()
        mask = np.isin(seg, self.geom_ids)
        if mask.sum() < self.min_pixels:
            return []
        ys, xs = np.nonzero(mask)
        box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
        return [Detection(box, 1.0, f"{phrase} (oracle)")]


def select(detections: list[Detection], min_score: float = 0.3) -> Detection | None:
    """The best-scoring detection at or above `min_score`: it fixes the hazard's identity."""
    good = [d for d in detections if d.score >= min_score]
    return max(good, key=lambda d: d.score) if good else None
