"""A lerobot ACT checkpoint to one static-shape OpenVINO graph, normalization included.

The graph takes what the robot has, the raw joint state and each camera's image as float RGB in
[0, 1] (channels first, the checkpoint's size), and gives the action chunk in the robot's units:
lerobot's mean/std normalization of the inputs and of the actions (its pre- and post-processor
steps, `(x - mean) / (std + eps)` and `y * std + mean`) is part of the graph, read from the
processor files saved with the checkpoint. The VAE is not used at inference (its latent is zero),
as in lerobot. Weights are stored as f32, f16 or int8 (NNCF weight compression); the manifest
says which, with the shapes and each file's sha256.

Needs torch, lerobot 0.6 (Python 3.12) and OpenVINO; the runtime needs OpenVINO only.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

PRECISIONS = ("f32", "f16", "int8")
EPS = 1e-8  # lerobot's NormalizerProcessorStep default


class ActExportError(ValueError):
    """A checkpoint this export cannot convert; str(exc) says which file and why."""


def read_mean_std(checkpoint: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """feature -> (mean, std) from the checkpoint's saved normalizer processor."""
    from safetensors.numpy import load_file

    files = sorted(checkpoint.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    if not files:
        raise ActExportError(f"{checkpoint}: no policy_preprocessor_step_*_normalizer_processor.safetensors")
    tensors = load_file(str(files[0]))
    stats = {}
    for key in tensors:
        if key.endswith(".mean"):
            feature = key.removesuffix(".mean")
            if feature + ".std" not in tensors:
                raise ActExportError(f"{files[0]}: {feature}.mean without {feature}.std")
            stats[feature] = (tensors[key].astype(np.float32), tensors[feature + ".std"].astype(np.float32))
    return stats


def _graph(policy, stats: dict):
    """The policy as one module: raw state and images in, unnormalized action chunk out."""
    import torch

    cfg = policy.config
    image_keys = list(cfg.image_features)
    missing = [k for k in ("observation.state", "action", *image_keys) if k not in stats]
    if missing:
        raise ActExportError(f"the normalizer has no mean/std for {', '.join(missing)}")

    def buffer(name: str, i: int) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(stats[name][i]))

    class ActGraph(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = policy.model
            for i, part in enumerate(("mean", "std")):
                self.register_buffer(f"state_{part}", buffer("observation.state", i))
                self.register_buffer(f"action_{part}", buffer("action", i))
                for j, key in enumerate(image_keys):
                    self.register_buffer(f"image{j}_{part}", buffer(key, i))

        def forward(self, state, *images):
            batch = {"observation.state": (state - self.state_mean) / (self.state_std + EPS)}
            batch["observation.images"] = [
                (img - getattr(self, f"image{j}_mean")) / (getattr(self, f"image{j}_std") + EPS)
                for j, img in enumerate(images)
            ]
            actions = self.model(batch)[0]
            return actions * self.action_std + self.action_mean

    return ActGraph().eval(), image_keys


def export(checkpoint: Path, out: Path, precision: str = "f32") -> dict:
    """Convert `checkpoint` (a directory as lerobot saves an ACT policy) into `out`."""
    if precision not in PRECISIONS:
        raise ActExportError(f"precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
    if not (checkpoint / "config.json").is_file():
        raise ActExportError(f"{checkpoint}: not a lerobot checkpoint directory (no config.json)")
    config = json.loads((checkpoint / "config.json").read_text())
    if config.get("type") != "act":
        raise ActExportError(f"{checkpoint}/config.json: type {config.get('type')!r}, not 'act'")
    stats = read_mean_std(checkpoint)
    import openvino as ov
    import torch
    from lerobot.policies.act.modeling_act import ACTPolicy

    policy = ACTPolicy.from_pretrained(str(checkpoint)).eval()
    graph, image_keys = _graph(policy, stats)
    cfg = policy.config
    state_dim = int(cfg.robot_state_feature.shape[0])
    shapes = {k: tuple(int(d) for d in cfg.image_features[k].shape) for k in image_keys}
    example = (torch.zeros(1, state_dim), *(torch.rand(1, *shapes[k]) for k in image_keys))
    torch.backends.mha.set_fastpath_enabled(False)  # OpenVINO converts the plain attention path
    with torch.no_grad():
        model = ov.convert_model(graph, example_input=example)
    for i, name in enumerate(["state", *[f"image{j}" for j in range(len(image_keys))]]):
        model.inputs[i].get_tensor().set_names({name})
    model.outputs[0].get_tensor().set_names({"actions"})
    if precision == "int8":
        import nncf

        model = nncf.compress_weights(model)
    out.mkdir(parents=True, exist_ok=True)
    xml = out / "act.xml"
    ov.save_model(model, str(xml), compress_to_fp16=precision == "f16")
    files = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (xml, xml.with_suffix(".bin"))}
    manifest = {
        "model": "act",
        "precision": precision,
        "source": str(checkpoint.resolve()),
        "state_dim": state_dim,
        "action_dim": int(cfg.action_feature.shape[0]),
        "chunk_size": int(cfg.chunk_size),
        "images": [{"key": k, "shape": list(shapes[k])} for k in image_keys],
        "files": files,
        "bin_bytes": xml.with_suffix(".bin").stat().st_size,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
