"""Hazard namer: instruction (+ image) -> the phrase the detector is prompted with.

Backends: `ConfiguredNamer` (a configured phrase, or the first of a candidate list the
instruction mentions) and `VlmNamer`, a vision-language model through OpenVINO GenAI's
`VLMPipeline`, loaded from a local model directory on the device the device map names.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


class NamerUnavailable(RuntimeError):
    """The configured namer cannot run here; the message says what is missing."""


class ConfiguredNamer:
    name = "configured"

    def __init__(self, phrase: str | None = None, candidates: list[str] | None = None) -> None:
        if not phrase and not candidates:
            raise ValueError("namer: give a phrase or a candidate list")
        self.phrase = phrase
        self.candidates = list(candidates or [])

    def name_hazard(self, instruction: str, image: np.ndarray | None = None) -> str:
        text = instruction.lower()
        for c in self.candidates:
            if c.lower() in text:
                return c
        return self.phrase or self.candidates[0]


PROMPT = (
    "The robot's task is: {instruction}\n"
    "Name the one object in the image that the robot must not touch while doing this task. "
    "Answer with a short noun phrase only.{candidates}"
)


class VlmNamer:
    name = "vlm"

    def __init__(
        self, model_dir: str | os.PathLike, device: str = "CPU", candidates: list[str] | None = None
    ):
        path = Path(model_dir).expanduser()
        if not path.is_dir():
            raise NamerUnavailable(
                f"namer: VLM model directory {path} not found; export one with "
                "`optimum-cli export openvino --model <vlm> <dir>` or use namer options {phrase: ...}"
            )
        try:
            import openvino_genai as ov_genai
        except ImportError:
            raise NamerUnavailable(
                "namer: openvino-genai is not installed (pip install openvino-genai)"
            ) from None
        self._genai = ov_genai
        self.pipeline = ov_genai.VLMPipeline(str(path), device)
        self.candidates = list(candidates or [])

    def name_hazard(self, instruction: str, image: np.ndarray | None = None) -> str:
        import openvino as ov

        extra = f" Choose from: {', '.join(self.candidates)}." if self.candidates else ""
        prompt = PROMPT.format(instruction=instruction, candidates=extra)
        kwargs = {"max_new_tokens": 16}
        if image is not None:
            kwargs["image"] = ov.Tensor(np.ascontiguousarray(image[None]))
        text = str(self.pipeline.generate(prompt, **kwargs)).strip().strip(".").lower()
        for c in self.candidates:
            if c.lower() in text:
                return c
        return text
