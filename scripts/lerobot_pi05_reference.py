"""lerobot's own pi0.5 (PI05Pytorch) as a reference for ours: parameter names, shapes and numbers.

Run with lerobot >= 0.6 importable (see the README, "pi0.5"):

    python scripts/lerobot_pi05_reference.py --write tests/fixtures/pi05_lerobot_params.json

writes every state-dict name and shape of lerobot's full-size pi0.5 (built on the meta device, so
no memory is allocated). Tests also import `build_reference` to build a reduced-size lerobot model
and check ours against it on shared random weights.

Two things are injected, and only here:
- torchvision: lerobot's package imports pull it in (its image transforms), but pi0.5's modules do
  not use it. Its PyPI build links CUDA and does not load against a CPU torch, so a stand-in module
  answers those imports when the real one is missing or broken.
- sizes: lerobot fixes the widths (gemma_2b, gemma_300m, SigLIP So400m, a 257152 vocabulary), so
  for a small model the configs are rewritten at the point where lerobot constructs its modules.
"""

from __future__ import annotations

import argparse
import importlib.abc
import importlib.machinery
import json
import sys
import types
from pathlib import Path


class _Anything(types.ModuleType):
    """A module whose every attribute is a fresh placeholder class (enough for import-time use)."""

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        value = type(name, (), {"__init__": lambda self, *a, **k: None})
        setattr(self, name, value)
        return value


class _TorchvisionStandIn(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        if fullname == "torchvision" or fullname.startswith("torchvision."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _Anything(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module) -> None:
        return None


def _torchvision_loads() -> bool:
    try:
        import torchvision  # noqa: F401
    except Exception:
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        return False
    return True


def import_lerobot_pi05():
    """lerobot's pi05 modeling module, or ImportError saying why not."""
    if not _torchvision_loads():
        sys.meta_path.insert(0, _TorchvisionStandIn())
    from lerobot.policies.pi05 import modeling_pi05

    return modeling_pi05


def lerobot_version() -> str:
    from importlib.metadata import version

    return version("lerobot")


def build_reference(small: dict | None = None, device: str = "cpu"):
    """lerobot's PI05Pytorch in float32; `small` overrides the fixed sizes (keys below).

    small = {"vision": dict(hidden_size, num_hidden_layers, num_attention_heads, intermediate_size,
    patch_size, image_size), "vlm": dict(width, depth, mlp_dim, num_heads, num_kv_heads, head_dim),
    "expert": dict(...same...), "vocab_size": int, "chunk_size": int, "max_action_dim": int}
    """
    import torch

    m = import_lerobot_pi05()
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    kwargs = {"dtype": "float32", "device": "cpu"}
    if small is not None:
        kwargs.update(
            chunk_size=small["chunk_size"],
            n_action_steps=small["chunk_size"],
            max_action_dim=small["max_action_dim"],
            image_resolution=(small["vision"]["image_size"],) * 2,
        )
    config = PI05Config(**kwargs)
    if small is None:
        with torch.device(device):
            return m.PI05Pytorch(config)

    real_variant, real_vlm_cls, real_expert_cls = (
        m.get_gemma_config,
        m.PaliGemmaForConditionalGenerationWithPiGemma,
        m.PiGemmaForCausalLM,
    )
    vocab = small["vocab_size"]

    def variant(name: str):
        spec = small["vlm"] if name == config.paligemma_variant else small["expert"]
        return m.GemmaConfig(**spec)

    def vlm_cls(config):
        for key, value in small["vision"].items():
            setattr(config.vision_config, key, value)
        config.vision_config.projection_dim = small["vlm"]["width"]
        config.text_config.vocab_size = vocab
        config._vocab_size = vocab
        config.image_token_index = vocab - 1
        return real_vlm_cls(config)

    def expert_cls(config):
        config.vocab_size = vocab
        return real_expert_cls(config)

    m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM = (
        variant,
        vlm_cls,
        expert_cls,
    )
    try:
        with torch.device(device):
            return m.PI05Pytorch(config)
    finally:
        m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM = (
            real_variant,
            real_vlm_cls,
            real_expert_cls,
        )


def parameter_table(model) -> dict[str, list[int]]:
    return {name: list(t.shape) for name, t in model.state_dict().items()}


SMALL = {
    "vision": {
        "hidden_size": 32,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "intermediate_size": 64,
        "patch_size": 8,
        "image_size": 32,
    },
    "vlm": {"width": 48, "depth": 2, "mlp_dim": 96, "num_heads": 4, "num_kv_heads": 1, "head_dim": 16},
    "expert": {"width": 32, "depth": 2, "mlp_dim": 64, "num_heads": 4, "num_kv_heads": 1, "head_dim": 16},
    "vocab_size": 512,
    "chunk_size": 10,
    "max_action_dim": 8,
}


def parity(seed: int = 0, steps: int = 10) -> dict:
    """Ours vs lerobot's on the same random weights, images, tokens and noise (float32)."""
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from edge_runtime.policy.pi05.checkpoint import load_state
    from edge_runtime.policy.pi05.config import NAMED_SPECS
    from edge_runtime.policy.pi05.model import Pi05Model

    torch.manual_seed(seed)
    ref = build_reference(SMALL).eval()
    with torch.no_grad():
        for p in ref.parameters():  # lerobot zero-initialises the adaptive norms: make every path count
            p.copy_(torch.randn_like(p) * 0.1)
    ours = Pi05Model(NAMED_SPECS["tiny"]).eval()
    load_state(ours, ref.state_dict(), "lerobot PI05Pytorch (small)")
    size = SMALL["vision"]["image_size"]
    images = [torch.rand(1, 3, size, size) * 2 - 1 for _ in range(3)]
    image_mask = [torch.tensor([True]), torch.tensor([True]), torch.tensor([False])]
    tokens = torch.randint(0, SMALL["vocab_size"], (1, 16))
    token_mask = torch.arange(16)[None] < 11
    noise = torch.randn(1, SMALL["chunk_size"], SMALL["max_action_dim"])
    with torch.no_grad():
        expected = ref.sample_actions(
            images, image_mask, tokens, token_mask, noise=noise.clone(), num_steps=steps
        )
        got = ours.sample_actions(
            torch.stack(images, dim=1),
            torch.stack(image_mask, dim=1),
            tokens,
            token_mask,
            noise.clone(),
            steps,
        )
    err = (got - expected).abs().max().item()
    return {
        "lerobot": lerobot_version(),
        "steps": steps,
        "max_abs_diff": err,
        "max_rel_diff": err / expected.abs().max().item(),
        "reference_abs_max": expected.abs().max().item(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", type=Path, help="write the parameter fixture (full-size, meta device)")
    parser.add_argument("--parity", action="store_true", help="print ours-vs-lerobot parity as JSON")
    args = parser.parse_args(argv)
    if args.parity:
        print(json.dumps(parity()))
        return 0
    if args.write is None:
        parser.error("give --write FILE or --parity")
    model = build_reference(device="meta")
    table = parameter_table(model)
    tied = sorted(
        name
        for name, t in model.state_dict(keep_vars=True).items()
        if any(t is other and name != n2 for n2, other in model.state_dict(keep_vars=True).items())
    )
    args.write.parent.mkdir(parents=True, exist_ok=True)
    header = {
        "source": f"lerobot {lerobot_version()} "
        "lerobot.policies.pi05.modeling_pi05.PI05Pytorch(PI05Config())",
        "command": "python scripts/lerobot_pi05_reference.py --write " + str(args.write),
        "tied": tied,
    }
    rows = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in table.items())
    args.write.write_text(json.dumps(header, indent=1)[:-2] + ',\n "parameters": {\n' + rows + "\n }\n}\n")
    print(f"wrote {len(table)} names to {args.write}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
