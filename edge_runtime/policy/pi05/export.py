"""Export pi0.5 to three static-shape OpenVINO graphs and a manifest.

- encode.xml:  images (1, C, 3, S, S) f32 in [-1, 1], tokens (1, T) i64 -> prefix (1, L, W)
- cache.xml:   prefix (1, L, W), prefix_mask (1, L) bool -> keys, values (depth, 1, kv, L, head_dim)
- denoise.xml: x_t (1, chunk, A), t (1,), keys, values, prefix_mask -> velocity (1, chunk, A)

Noise is an input of the flow loop (on the host), so no graph holds a random op. Weights are
stored as f32, f16 (OpenVINO's FP16 compression) or int8 (NNCF weight compression, asymmetric
per channel); activations stay in the device's inference precision.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch

from ...app.progress import Stages
from .config import NAMED_SPECS, Pi05Spec, ServingShape
from .model import Pi05Model

GRAPHS = ("encode", "cache", "denoise")
WEIGHT_FORMATS = ("f32", "f16", "int8")
MANIFEST_VERSION = 1


class _Encode(torch.nn.Module):
    def __init__(self, model: Pi05Model) -> None:
        super().__init__()
        self.model = model

    def forward(self, images, tokens):
        return self.model.embed_prefix(images, tokens)


class _Cache(_Encode):
    def forward(self, prefix, prefix_mask):
        return self.model.prefix_cache(prefix, prefix_mask)


class _Denoise(_Encode):
    def forward(self, x_t, t, keys, values, prefix_mask):
        return self.model.denoise(x_t, t, keys, values, prefix_mask)


def example_inputs(spec: Pi05Spec, shape: ServingShape, seed: int = 0) -> dict[str, dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    s, L = spec.vision.image_size, shape.prefix_len(spec)
    kv = (spec.vlm.depth, 1, spec.vlm.kv_heads, L, spec.vlm.head_dim)
    return {
        "encode": {
            "images": torch.rand(1, shape.cameras, 3, s, s, generator=g) * 2 - 1,
            "tokens": torch.randint(0, spec.vocab_size, (1, shape.text_tokens), generator=g),
        },
        "cache": {
            "prefix": torch.randn(1, L, spec.vlm.width, generator=g),
            "prefix_mask": torch.ones(1, L, dtype=torch.bool),
        },
        "denoise": {
            "x_t": torch.randn(1, shape.chunk_size, spec.max_action_dim, generator=g),
            "t": torch.ones(1),
            "keys": torch.randn(*kv, generator=g),
            "values": torch.randn(*kv, generator=g),
            "prefix_mask": torch.ones(1, L, dtype=torch.bool),
        },
    }


OUTPUT_NAMES = {"encode": ["prefix"], "cache": ["keys", "values"], "denoise": ["velocity"]}


def random_model(name: str, seed: int = 0) -> Pi05Model:
    """A random-weight model of a named architecture; every weight (norms included) is nonzero."""
    if name not in NAMED_SPECS:
        raise ValueError(f"unknown random config {name!r} (known: {', '.join(NAMED_SPECS)})")
    torch.manual_seed(seed)
    model = Pi05Model(NAMED_SPECS[name])
    with torch.no_grad():
        for p in model.parameters():
            fan_in = p.shape[-1] if p.ndim > 1 else 1
            p.copy_(torch.randn_like(p) * (0.1 if p.ndim == 1 else fan_in**-0.5))
    return model.eval()


def _convert(model: Pi05Model, which: str, inputs: dict[str, torch.Tensor]):
    import openvino as ov

    wrapper = {"encode": _Encode, "cache": _Cache, "denoise": _Denoise}[which](model).eval()
    with torch.no_grad():
        ov_model = ov.convert_model(
            wrapper,
            example_input=tuple(inputs.values()),
            input=[(name, tuple(t.shape)) for name, t in inputs.items()],
        )
    for out, name in zip(ov_model.outputs, OUTPUT_NAMES[which], strict=True):
        out.get_tensor().set_names({name})
    return ov_model


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def export(
    model: Pi05Model,
    out: Path,
    shape: ServingShape,
    weights: str = "f32",
    source: dict | None = None,
    tokenizer: Path | None = None,
    normalization: dict | None = None,
    around_graph: Callable[[str], contextlib.AbstractContextManager] | None = None,
    progress: bool = False,
) -> dict:
    """Write encode/cache/denoise graphs and manifest.json into `out`; returns the manifest.

    `around_graph(name)`, when given, is entered around each graph's conversion: the full-size
    export uses it to hold only that graph's weights in memory. `progress` draws a bar on stderr,
    one tick per graph stage (a full-size export takes minutes)."""
    import openvino as ov

    if weights not in WEIGHT_FORMATS:
        raise ValueError(f"weights must be one of {WEIGHT_FORMATS}, got {weights!r}")
    spec = model.spec
    if shape.chunk_size != spec.chunk_size:
        raise ValueError(f"chunk {shape.chunk_size} != the model's chunk_size {spec.chunk_size}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.backends.mha.set_fastpath_enabled(False)
    examples = example_inputs(spec, shape)
    graphs = {}
    t0 = time.perf_counter()
    stages = 3 if weights == "int8" else 2  # convert, (compress,) save
    ticks = Stages(len(GRAPHS) * stages, "export pi05", on=progress)
    for which in GRAPHS:
        with around_graph(which) if around_graph is not None else contextlib.nullcontext():
            ov_model = _convert(model, which, examples[which])
            ticks.done(f"{which}: converted")
            if weights == "int8":
                import nncf

                ov_model = nncf.compress_weights(ov_model, mode=nncf.CompressWeightsMode.INT8_ASYM)
                ticks.done(f"{which}: int8 weights")
            xml = out / f"{which}.xml"
            ov.save_model(ov_model, xml, compress_to_fp16=weights == "f16")
            ticks.done(f"{which}: saved")
            del ov_model
        graphs[which] = {
            "xml": xml.name,
            "bin_bytes": xml.with_suffix(".bin").stat().st_size,
            "bin_sha256": _sha256(xml.with_suffix(".bin")),
            "inputs": {name: list(t.shape) for name, t in examples[which].items()},
            "outputs": OUTPUT_NAMES[which],
        }
    if tokenizer is not None:
        shutil.copyfile(tokenizer, out / "tokenizer.model")
    manifest = {
        "format": "edge-runtime pi05 openvino",
        "version": MANIFEST_VERSION,
        "spec": spec.to_dict(),
        "shape": asdict(shape),
        "prefix_len": shape.prefix_len(spec),
        "weights": weights,
        "parameters": sum(p.numel() for p in model.parameters()),
        "graphs": graphs,
        "tokenizer": "tokenizer.model" if tokenizer is not None else None,
        "normalization": normalization,
        "source": source or {},
        "export_s": round(time.perf_counter() - t0, 2),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    ticks.close()
    return manifest


def read_normalizer_stats(path: Path) -> dict:
    """q01/q99 of state and action from a lerobot normalizer `.safetensors` (pi0.5 uses quantiles)."""
    from safetensors.numpy import load_file

    tensors = load_file(str(path))
    out: dict[str, dict] = {}
    for feature, key in (("state", "observation.state"), ("action", "action")):
        found = {}
        for q in ("q01", "q99"):
            names = [k for k in tensors if k.endswith(f"{key}.{q}")]
            if not names:
                raise ValueError(
                    f"{path}: no '{key}.{q}' tensor (keys: {', '.join(sorted(tensors)[:8])} ...)"
                )
            found[q] = tensors[names[0]].astype(float).ravel().tolist()
        out[feature] = found
    return out
