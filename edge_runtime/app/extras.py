"""Optional parts: which extra brings each one, and one line (exit 2) instead of a traceback when
a command needs a part that is not installed."""

from __future__ import annotations

import sys
from collections.abc import Callable

_EXPORT = "pip install torch==2.13.0 (the CPU build), then pip install -e '.[export]'"
# Top-level module -> how to get it.
EXTRAS = {
    "torch": _EXPORT,
    "transformers": "pip install -e '.[export]'",
    "nncf": "pip install -e '.[export]'",
    "safetensors": "pip install -e '.[export]'",
    "openvino": "pip install -e '.[openvino]'",
    "tokenizers": "pip install -e '.[openvino]'",
    "sentencepiece": "pip install -e '.[openvino]'",
    "openvino_genai": "pip install -e '.[vlm]'",
    "cvxpy": "pip install -e '.[profile]'",
    "matplotlib": "pip install -e '.[profile]'",
    "lerobot": "pip install -e '.[robot]'",
    "pyrealsense2": "pip install -e '.[robot]'",
    "rerun": "pip install -e '.[rerun]'",
    "ray": "pip install -e '.[cluster]'",
    "grpc": "pip install -e '.[remote]'",
    "torchvision": "pip install -e '.[remote]' (lerobot's async inference imports it)",
}


def missing_extra(exc: ImportError) -> str | None:
    """The one-line message for a missing optional module, or None when it is not one of ours."""
    name = (exc.name or "").split(".")[0]
    hint = EXTRAS.get(name)
    return None if hint is None else f"needs {name}, which is not installed: {hint}"


def run_command(prog: str, command: Callable[[], int | None]) -> int:
    """Run a command; a missing optional part becomes one line on stderr and exit code 2."""
    try:
        return int(command() or 0)
    except ImportError as exc:
        message = missing_extra(exc)
        if message is None:
            raise
        print(f"{prog}: {message}", file=sys.stderr)
        return 2
