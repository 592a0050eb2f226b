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
    """Boxes of the pixels whose geom id belongs to a hazard (simulator ground truth): one box per
    group of geom ids (one group per hazard body), in the groups' order."""

    name = "oracle-segmentation (simulator ground truth, not a detector)"

    def __init__(self, segmentation_source, geom_ids, min_pixels: int = 20) -> None:
        """`geom_ids`: one hazard's geom ids, or a list of such lists, one per hazard."""
        self.segmentation_source = segmentation_source
        ids = list(geom_ids)
        groups = ids if ids and not np.isscalar(ids[0]) else [ids]
        self.groups = [np.asarray(sorted(g)) for g in groups]
        self.min_pixels = min_pixels

    def detect(self, image: np.ndarray, phrase: str) -> list[Detection]:
        seg = self.segmentation_source()
        out = []
        for i, ids in enumerate(self.groups):
            mask = np.isin(seg, ids)
            if mask.sum() < self.min_pixels:
                continue
            ys, xs = np.nonzero(mask)
            box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
            # the groups' order is the scores' order, so that `select_top` keeps the first hazards
            out.append(Detection(box, 1.0 - 1e-3 * i, f"{phrase} (oracle)"))
        return out


def select(detections: list[Detection], min_score: float = 0.3) -> Detection | None:
    """The best-scoring detection at or above `min_score`: it fixes the hazard's identity."""
    good = [d for d in detections if d.score >= min_score]
    return max(good, key=lambda d: d.score) if good else None


def _iou(a: tuple, b: tuple) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def select_top(
    detections: list[Detection], k: int, min_score: float = 0.3, max_iou: float = 0.5
) -> list[Detection]:
    """Up to `k` detections at or above `min_score`, best first; a box overlapping a better one by
    more than `max_iou` is the same object seen twice and is dropped. Each one kept is a hazard."""
    kept: list[Detection] = []
    for d in sorted((d for d in detections if d.score >= min_score), key=lambda d: -d.score):
        if len(kept) == k:
            break
        if all(_iou(d.box, o.box) <= max_iou for o in kept):
            kept.append(d)
    return kept
