"""pi0.5's inputs on the host: the prompt with the discretized state, and image preprocessing.

pi0.5 reads the robot state as text: each normalized state value in [-1, 1] becomes one of 256
bins, and the prompt is "Task: <instruction>, State: <bins>;\\nAction: " (openpi, lerobot). The
tokenizer is PaliGemma's SentencePiece model; a BOS token leads and padding trails, masked.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

STATE_BINS = 256
BOS_ID = 2
PAD_ID = 0


class PromptTooLong(ValueError):
    pass


def discretize_state(state: np.ndarray) -> np.ndarray:
    """Normalized state in [-1, 1] -> bin indices 0..255 (values outside are clipped to the end bins)."""
    edges = np.linspace(-1.0, 1.0, STATE_BINS + 1)[:-1]
    return np.clip(np.digitize(np.asarray(state, dtype=float), edges) - 1, 0, STATE_BINS - 1)


def format_prompt(task: str, state: np.ndarray) -> str:
    cleaned = task.strip().replace("_", " ").replace("\n", " ")
    bins = " ".join(str(int(b)) for b in discretize_state(state))
    return f"Task: {cleaned}, State: {bins};\nAction: "


class PromptTokenizer:
    """SentencePiece tokenizer with a fixed budget (the exported text length)."""

    def __init__(self, model_file: Path, budget: int) -> None:
        import sentencepiece as spm

        model_file = Path(model_file)
        if not model_file.is_file():
            raise FileNotFoundError(f"{model_file}: no SentencePiece model (PaliGemma's tokenizer.model)")
        self.sp = spm.SentencePieceProcessor(model_file=str(model_file))
        self.budget = budget

    @property
    def vocab_size(self) -> int:
        return self.sp.get_piece_size()

    def encode(self, task: str, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ids = [BOS_ID, *self.sp.encode(format_prompt(task, state))]
        if len(ids) > self.budget:
            raise PromptTooLong(
                f"prompt needs {len(ids)} tokens but the export's text budget is {self.budget}: "
                "export with a larger --text-tokens or shorten the instruction"
            )
        tokens = np.full(self.budget, PAD_ID, dtype=np.int64)
        tokens[: len(ids)] = ids
        return tokens, np.arange(self.budget) < len(ids)


def preprocess_image(rgb: np.ndarray, size: int) -> np.ndarray:
    """HxWx3 uint8 RGB -> 3xSxS float32 in [-1, 1]: aspect-preserving resize, centered black padding."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an HxWx3 uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    h, w = rgb.shape[:2]
    ratio = max(w / size, h / size)
    rh, rw = int(h / ratio), int(w / ratio)
    resized = cv2.resize(rgb, (rw, rh), interpolation=cv2.INTER_LINEAR)
    out = np.zeros((size, size, 3), dtype=np.uint8)
    top, left = (size - rh) // 2, (size - rw) // 2
    out[top : top + rh, left : left + rw] = resized
    return (out.transpose(2, 0, 1).astype(np.float32) / 127.5) - 1.0
