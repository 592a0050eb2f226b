"""Grounding DINO on OpenVINO: the open-vocabulary detector backend (no torch at run time).

Loads what `edge-runtime export detector` wrote: detector.xml, the tokenizer (tokenizer.json)
and manifest.json (static image size and text length). A query's score is the largest sigmoid
logit over the phrase's tokens; boxes come out as normalized (cx, cy, w, h) and are returned in
pixels of the input image.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .detector import Detection

SPECIAL_IDS = (0, 101, 102, 1012, 1029)


class DetectorUnavailable(RuntimeError):
    """The detector cannot run here; the message says what is missing."""


class GroundingDinoDetector:
    name = "grounding-dino (OpenVINO)"

    def __init__(
        self,
        model_dir: str | os.PathLike,
        device: str = "CPU",
        box_threshold: float = 0.3,
        precision: str | None = None,
        properties: dict[str, object] | None = None,
    ) -> None:
        """`properties`: OpenVINO's compile configuration (the device map's detector options)."""
        path = Path(model_dir).expanduser()
        if not (path / "manifest.json").is_file() or not (path / "detector.xml").is_file():
            raise DetectorUnavailable(
                f"detector: no exported model in {path} (need detector.xml and manifest.json; run "
                "`edge-runtime export detector --checkpoint <grounding-dino dir> --out <dir>`)"
            )
        self.manifest = json.loads((path / "manifest.json").read_text())
        if self.manifest.get("kind") != "grounding-dino":
            raise DetectorUnavailable(f"detector: {path}/manifest.json is not a grounding-dino export")
        import openvino as ov
        from tokenizers import Tokenizer

        core = ov.Core()
        available = core.available_devices
        if device != "AUTO" and not any(d == device or d.startswith(device + ".") for d in available):
            raise DetectorUnavailable(
                f"detector: device {device} not available; available: {', '.join(available)}"
            )
        config = dict(properties or {})
        if precision:
            config["INFERENCE_PRECISION_HINT"] = precision
        self.compiled = core.compile_model(core.read_model(path / "detector.xml"), device, config)
        self.device = device
        self.tokenizer = Tokenizer.from_file(str(path / "tokenizer.json"))
        self.text_len = int(self.manifest["text_len"])
        self.size = tuple(self.manifest["image_size"])
        self.mean = np.array(self.manifest["mean"], dtype=np.float32)
        self.std = np.array(self.manifest["std"], dtype=np.float32)
        self.box_threshold = box_threshold

    def encode_text(self, phrase: str) -> dict[str, np.ndarray]:
        prompt = phrase.strip().lower()
        if not prompt.endswith("."):
            prompt += " ."
        ids = self.tokenizer.encode(prompt).ids[: self.text_len]
        input_ids = np.zeros((1, self.text_len), dtype=np.int64)
        input_ids[0, : len(ids)] = ids
        mask = (input_ids != 0).astype(np.int64)
        return {"input_ids": input_ids, "attention_mask": mask, "token_type_ids": np.zeros_like(input_ids)}

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        import cv2

        h, w = self.size
        resized = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        return ((resized - self.mean) / self.std).transpose(2, 0, 1)[None].astype(np.float32)

    def infer(self, pixels: np.ndarray, text: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        out = self.compiled({"pixel_values": pixels, **text})
        return np.asarray(out["logits"]), np.asarray(out["pred_boxes"])

    def detect(self, image: np.ndarray, phrase: str) -> list[Detection]:
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"detector: expected an HxWx3 RGB image, got shape {image.shape}")
        text = self.encode_text(phrase)
        logits, boxes = self.infer(self.preprocess(image), text)
        return decode(
            logits[0],
            boxes[0],
            text["input_ids"][0],
            image.shape[1],
            image.shape[0],
            self.box_threshold,
            phrase,
        )


def decode(
    logits: np.ndarray,
    boxes: np.ndarray,
    input_ids: np.ndarray,
    width: int,
    height: int,
    threshold: float,
    phrase: str,
) -> list[Detection]:
    """Queries above threshold, best first: score = max sigmoid over the phrase tokens."""
    phrase_tokens = ~np.isin(input_ids, SPECIAL_IDS)
    if not phrase_tokens.any():
        return []
    probs = 1.0 / (1.0 + np.exp(-logits[:, : input_ids.size]))
    scores = probs[:, phrase_tokens].max(axis=1)
    out = []
    for q in np.argsort(-scores):
        if scores[q] < threshold:
            break
        cx, cy, bw, bh = boxes[q]
        x0, x1 = np.clip([(cx - bw / 2) * width, (cx + bw / 2) * width], 0, width)
        y0, y1 = np.clip([(cy - bh / 2) * height, (cy + bh / 2) * height], 0, height)
        out.append(Detection((float(x0), float(y0), float(x1), float(y1)), float(scores[q]), phrase))
    return out
