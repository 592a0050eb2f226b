"""pi0.5 on OpenVINO at run time: compile the exported graphs, run the flow loop on the host.

No torch here. A call is encode -> cache -> `steps` denoise requests; the cache's K/V tensors are
handed to the denoise request without a copy. Each call returns its actions with the timing of
each part, so that `profile` and the dashboard can show where the time goes.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..chunk import PolicyChunk, PolicyTiming
from .config import Pi05Spec, ServingShape
from .guidance import ChunkGuide, guided_step
from .prompt import PromptTokenizer, preprocess_image

SUPPORTED_MANIFEST = ("edge-runtime pi05 openvino", 1)


class Pi05RuntimeError(RuntimeError):
    pass


@dataclass
class Pi05Observation:
    images: list[np.ndarray]  # HxWx3 uint8 RGB, one per real camera, in the export's camera order
    state: np.ndarray  # normalized to [-1, 1] (the checkpoint's normalizer runs before this)
    task: str
    noise: np.ndarray | None = None  # (chunk, max_action_dim); drawn when None


def read_manifest(directory: Path) -> dict:
    directory = Path(directory)
    if not directory.is_dir():
        raise Pi05RuntimeError(f"{directory}: no such export directory (run `edge-runtime export pi05`)")
    path = directory / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise Pi05RuntimeError(f"{path}: missing (not an `edge-runtime export pi05` directory)") from None
    except json.JSONDecodeError as exc:
        raise Pi05RuntimeError(f"{path}: not JSON ({exc})") from None
    found = (manifest.get("format"), manifest.get("version"))
    if found != SUPPORTED_MANIFEST:
        raise Pi05RuntimeError(f"{path}: format/version {found} is not {SUPPORTED_MANIFEST}")
    for name in ("encode", "cache", "denoise"):
        graph = manifest.get("graphs", {}).get(name)
        if graph is None:
            raise Pi05RuntimeError(f"{path}: key graphs.{name} missing")
        xml = directory / graph["xml"]
        if not xml.is_file() or not xml.with_suffix(".bin").is_file():
            raise Pi05RuntimeError(f"{xml}: listed in the manifest but missing")
        if xml.with_suffix(".bin").stat().st_size != graph["bin_bytes"]:
            raise Pi05RuntimeError(
                f"{xml.with_suffix('.bin')}: size differs from the manifest (mixed exports?)"
            )
    return manifest


def check_device(core, device: str) -> None:
    available = core.available_devices
    if device.split(".")[0] not in {d.split(".")[0] for d in available}:
        raise Pi05RuntimeError(
            f"OpenVINO device {device!r} is not available on this machine (available: {', '.join(available)})"
        )


def single_thread_precision(device: str, config: dict, capabilities) -> str | None:
    """The precision to pin, or None. OpenVINO 2026.4's CPU plugin dies of SIGFPE compiling the
    denoise graph with one inference thread at its default bf16 precision (seen on a Xeon with
    AMX); f32 on one thread compiles. Only that case is changed: one thread, no precision asked
    for, a CPU that would default to bf16."""
    if not device.upper().startswith("CPU") or config.get("INFERENCE_PRECISION_HINT") is not None:
        return None
    if config.get("INFERENCE_NUM_THREADS") != 1 or "BF16" not in capabilities:
        return None
    return "f32"


class Pi05Runtime:
    """Compiled pi0.5 graphs plus the host flow loop; callable as a chunked policy."""

    def __init__(
        self,
        directory: Path,
        device: str = "CPU",
        steps: int = 10,
        cache_dir: Path | None = None,
        precision: str | None = None,
        seed: int = 0,
        properties: dict[str, object] | None = None,
    ) -> None:
        """`properties` is OpenVINO's compile configuration (threads, streams, precision: the
        device map's `InferenceOptions.openvino_properties`); `precision` is a shortcut for its
        INFERENCE_PRECISION_HINT."""
        import openvino as ov

        self.directory = Path(directory)
        self.manifest = read_manifest(self.directory)
        self.spec = Pi05Spec.from_dict(self.manifest["spec"])
        self.shape = ServingShape(**self.manifest["shape"])
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        self.steps = steps
        self.device = device
        core = ov.Core()
        check_device(core, device)
        if cache_dir is not None:
            Path(cache_dir).mkdir(parents=True, exist_ok=True)
            core.set_property({"CACHE_DIR": str(cache_dir)})
        config: dict[str, object] = {"PERFORMANCE_HINT": "LATENCY", **(properties or {})}
        if precision is not None:
            config["INFERENCE_PRECISION_HINT"] = precision
        if device.upper().startswith("CPU"):
            pinned = single_thread_precision(
                device, config, core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")
            )
            if pinned is not None:
                config["INFERENCE_PRECISION_HINT"] = pinned
        self.properties = dict(config)
        t0 = time.perf_counter()
        self.compiled = {  # by graph name; profile reads the precision each one was compiled at
            name: core.compile_model(str(self.directory / g["xml"]), device, config)
            for name, g in self.manifest["graphs"].items()
        }
        self.compile_s = time.perf_counter() - t0
        self._req = {name: c.create_infer_request() for name, c in self.compiled.items()}
        tok = self.manifest.get("tokenizer")
        self.tokenizer = PromptTokenizer(self.directory / tok, self.shape.text_tokens) if tok else None
        self._rng = np.random.default_rng(seed)
        size = self.spec.vision.image_size
        self._blank = np.full((3, size, size), -1.0, np.float32)

    @property
    def weight_bytes(self) -> int:
        return sum(g["bin_bytes"] for g in self.manifest["graphs"].values())

    @property
    def kv_cache_bytes(self) -> int:
        v = self.spec.vlm
        return 2 * v.depth * v.kv_heads * self.manifest["prefix_len"] * v.head_dim * 4

    def sample(
        self,
        images: np.ndarray,
        image_mask: np.ndarray,
        tokens: np.ndarray,
        token_mask: np.ndarray,
        noise: np.ndarray,
        steps: int | None = None,
        guide: ChunkGuide | None = None,
    ) -> PolicyChunk:
        """Preprocessed inputs (camera slots and text padded to the export's shape) -> one chunk.
        `guide`: project the predicted clean chunk at its flow times (guidance.py)."""
        steps = self.steps if steps is None else steps
        p = self.spec.vision.patches
        mask = np.concatenate([np.repeat(np.asarray(image_mask, bool), p), np.asarray(token_mask, bool)])[
            None
        ]
        t0 = time.perf_counter()
        enc = self._req["encode"]
        enc.infer({"images": images[None].astype(np.float32, copy=False), "tokens": tokens[None]})
        t1 = time.perf_counter()
        cache = self._req["cache"]
        cache.infer({"prefix": enc.get_output_tensor(0), "prefix_mask": mask})
        t2 = time.perf_counter()
        den = self._req["denoise"]
        den.set_tensor("keys", cache.get_tensor("keys"))
        den.set_tensor("values", cache.get_tensor("values"))
        x = np.array(noise, dtype=np.float32)[None]
        dt = -1.0 / steps
        t_in = np.empty(1, np.float32)
        for step in range(steps):
            t = 1.0 + step * dt
            t_in[0] = t
            den.infer({"x_t": x, "t": t_in, "prefix_mask": mask})
            v = den.get_output_tensor(0).data
            if guide is not None and guide.active(t):
                guided_step(x, v, t, dt, guide)
            else:
                x += dt * v
        t3 = time.perf_counter()
        ms = 1e3
        timing = PolicyTiming(
            (t3 - t0) * ms, (t1 - t0) * ms, (t2 - t1) * ms, (t3 - t2) * ms, steps,
            guide_ms=guide.record.ms if guide is not None else None,
        )  # fmt: skip
        return PolicyChunk(x[0].copy(), timing)

    def prepare(self, obs: Pi05Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Observation -> (images, image_mask, tokens, token_mask) in the export's static shape."""
        c = self.shape.cameras
        if not 1 <= len(obs.images) <= c:
            raise ValueError(f"got {len(obs.images)} camera images; this export takes 1..{c}")
        if self.tokenizer is None:
            raise Pi05RuntimeError(
                f"{self.directory}: exported without a tokenizer (pass --tokenizer to export)"
            )
        size = self.spec.vision.image_size
        slots = [preprocess_image(im, size) for im in obs.images]
        slots += [self._blank] * (c - len(slots))  # masked slots: never attended, as in lerobot
        image_mask = np.arange(c) < len(obs.images)
        tokens, token_mask = self.tokenizer.encode(obs.task, obs.state)
        return np.stack(slots), image_mask, tokens, token_mask

    def __call__(self, obs: Pi05Observation, guide: ChunkGuide | None = None) -> PolicyChunk:
        noise = obs.noise
        if noise is None:
            noise = self._rng.standard_normal((self.shape.chunk_size, self.spec.max_action_dim)).astype(
                np.float32
            )
        return self.sample(*self.prepare(obs), noise, guide=guide)
