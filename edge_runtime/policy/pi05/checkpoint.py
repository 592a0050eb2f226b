"""Loading lerobot pi0.5 checkpoints (`model.safetensors` + `config.json`) into `Pi05Model`, strictly.

lerobot saves the policy's state dict with or without a leading `model.`; both are accepted.
The two language-model heads (`...paligemma.lm_head.weight`, `...gemma_expert.lm_head.weight`)
are in lerobot's module but no action depends on them: they are the only names dropped. Any
other missing or unexpected name, or any shape mismatch, is an error that lists them.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .config import GemmaSpec, Pi05Spec, VisionSpec
from .model import Pi05Model

UNUSED_KEYS = (
    "paligemma_with_expert.paligemma.lm_head.weight",
    "paligemma_with_expert.gemma_expert.lm_head.weight",
)
_VARIANTS = {
    "gemma_2b": GemmaSpec(2048, 18, 16384, 8, 1, 256),
    "gemma_300m": GemmaSpec(1024, 18, 4096, 8, 1, 256),
}


class CheckpointError(ValueError):
    pass


def spec_from_lerobot_config(path: Path) -> Pi05Spec:
    """The architecture a lerobot pi05 `config.json` describes."""
    try:
        cfg = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: cannot read lerobot config ({exc})") from exc
    if cfg.get("type", "pi05") != "pi05":
        raise CheckpointError(f"{path}: key 'type' is {cfg.get('type')!r}, expected 'pi05'")
    try:
        vlm, expert = (
            _VARIANTS[cfg.get("paligemma_variant", "gemma_2b")],
            _VARIANTS[cfg.get("action_expert_variant", "gemma_300m")],
        )
    except KeyError as exc:
        raise CheckpointError(f"{path}: unknown Gemma variant {exc} (known: {sorted(_VARIANTS)})") from None
    res = cfg.get("image_resolution", [224, 224])
    return Pi05Spec(
        vision=VisionSpec(image_size=int(res[0])),
        vlm=vlm,
        expert=expert,
        max_action_dim=int(cfg.get("max_action_dim", 32)),
        chunk_size=int(cfg.get("chunk_size", 50)),
    )


def normalize_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k.removeprefix("model."): v for k, v in state.items()}


def load_state(model: Pi05Model, state: dict[str, torch.Tensor], source: str) -> None:
    state = {k: v for k, v in normalize_keys(state).items() if k not in UNUSED_KEYS}
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or wrong:
        lines = [f"{source}: does not match the pi0.5 architecture"]
        for label, keys in (("missing", missing), ("unexpected", unexpected)):
            if keys:
                lines.append(
                    f"  {len(keys)} {label}: " + ", ".join(keys[:5]) + (" ..." if len(keys) > 5 else "")
                )
        for k in wrong[:5]:
            lines.append(f"  shape of {k}: checkpoint {tuple(state[k].shape)}, model {tuple(own[k].shape)}")
        raise CheckpointError("\n".join(lines))
    model.load_state_dict({k: v.to(torch.float32) for k, v in state.items()}, strict=True)


def load_checkpoint(directory: Path) -> Pi05Model:
    """A lerobot pi05 checkpoint directory -> Pi05Model in float32, eval mode."""
    from safetensors.torch import load_file

    directory = Path(directory)
    weights, config = directory / "model.safetensors", directory / "config.json"
    for f in (weights, config):
        if not f.is_file():
            raise CheckpointError(f"{directory}: no {f.name} (expected a lerobot pi05 checkpoint directory)")
    model = Pi05Model(spec_from_lerobot_config(config))
    load_state(model, load_file(str(weights)), str(weights))
    return model.eval()
