"""An exported ACT (`edge-runtime export act`) on an OpenVINO device: one call per action chunk.

OpenVINO only (no torch): the graph holds the normalization, so a call takes the joint state in
the checkpoint's units and each camera's uint8 RGB frame (resized here to the export's size) and
returns the chunk (chunk_size, action_dim) in the same units.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


class ActRuntimeError(RuntimeError):
    """An export that cannot be used; str(exc) names the file and why."""


class ActRuntime:
    def __init__(self, export_dir: str | Path, device: str = "CPU", properties: dict | None = None) -> None:
        import openvino as ov

        self.dir = Path(export_dir)
        manifest_path = self.dir / "manifest.json"
        if not manifest_path.is_file():
            raise ActRuntimeError(
                f"{manifest_path}: no such file (export the checkpoint with `edge-runtime export act`)"
            )
        self.manifest = json.loads(manifest_path.read_text())
        if self.manifest.get("model") != "act":
            raise ActRuntimeError(f"{manifest_path}: model {self.manifest.get('model')!r}, not 'act'")
        core = ov.Core()
        self.device = device
        self.compiled = core.compile_model(str(self.dir / "act.xml"), device, properties or {})
        self.request = self.compiled.create_infer_request()
        self.images = [tuple(i["shape"]) for i in self.manifest["images"]]  # (3, H, W) each
        self.last_ms = 0.0

    @property
    def chunk_size(self) -> int:
        return int(self.manifest["chunk_size"])

    def _image(self, frame: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
        import cv2

        _, h, w = shape
        if frame.shape[:2] != (h, w):
            frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
        return (frame.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]

    def infer(self, state: np.ndarray, *images: np.ndarray) -> np.ndarray:
        """Raw inputs as the graph takes them: state (1, n) and each image (1, 3, H, W) in [0, 1]."""
        t0 = time.perf_counter()
        out = self.request.infer([np.asarray(state, np.float32), *images])
        self.last_ms = (time.perf_counter() - t0) * 1e3
        return np.array(out[self.compiled.outputs[0]][0])

    def predict(self, state: np.ndarray, frames: list[np.ndarray]) -> np.ndarray:
        """The action chunk for one observation: state (n,), frames uint8 (H, W, 3) per camera."""
        if len(frames) != len(self.images):
            raise ValueError(f"the export takes {len(self.images)} camera images, got {len(frames)}")
        images = [self._image(f, s) for f, s in zip(frames, self.images, strict=True)]
        return self.infer(np.asarray(state, np.float32)[None], *images)
