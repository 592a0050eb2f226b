"""pi0.5 architecture sizes and serving shapes, as data (no torch: the runtime reads these too).

`Pi05Spec` is the architecture (what the weights fix); `ServingShape` is what one export fixes
for static-shape devices: cameras, text budget, chunk. Flow steps are a runtime choice.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class VisionSpec:
    """SigLIP vision tower (PaliGemma's is So400m/14 at 224 px: 256 patches per image)."""

    width: int = 1152
    depth: int = 27
    heads: int = 16
    mlp_dim: int = 4304
    patch: int = 14
    image_size: int = 224

    @property
    def patches(self) -> int:
        return (self.image_size // self.patch) ** 2


@dataclass(frozen=True)
class GemmaSpec:
    """One Gemma decoder stack (openpi's `gemma_2b` / `gemma_300m` variants by default)."""

    width: int = 2048
    depth: int = 18
    mlp_dim: int = 16384
    heads: int = 8
    kv_heads: int = 1
    head_dim: int = 256


@dataclass(frozen=True)
class Pi05Spec:
    vision: VisionSpec = field(default_factory=VisionSpec)
    vlm: GemmaSpec = field(default_factory=GemmaSpec)
    expert: GemmaSpec = field(default_factory=lambda: GemmaSpec(1024, 18, 4096, 8, 1, 256))
    vocab_size: int = 257152
    max_action_dim: int = 32
    chunk_size: int = 50
    min_period: float = 4e-3
    max_period: float = 4.0
    rms_eps: float = 1e-6
    vision_eps: float = 1e-6

    def __post_init__(self) -> None:
        v, e = self.vlm, self.expert
        if v.depth != e.depth:
            raise ValueError(f"vlm depth {v.depth} != expert depth {e.depth}: pi0.5 pairs layer by layer")
        if (v.kv_heads, v.head_dim) != (e.kv_heads, e.head_dim):
            raise ValueError(
                "vlm and expert must share kv_heads and head_dim (the expert reads the prefix cache)"
            )
        if v.heads % v.kv_heads or e.heads % e.kv_heads:
            raise ValueError("heads must be a multiple of kv_heads")
        if e.width % 2:
            raise ValueError("expert width must be even (sinusoidal time embedding)")
        if self.vision.image_size % self.vision.patch:
            raise ValueError("image_size must be a multiple of patch")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Pi05Spec:
        d = dict(d)
        return cls(
            vision=VisionSpec(**d.pop("vision")),
            vlm=GemmaSpec(**d.pop("vlm")),
            expert=GemmaSpec(**d.pop("expert")),
            **d,
        )


@dataclass(frozen=True)
class ServingShape:
    """What one exported set of graphs is fixed to (static shapes; the NPU needs them)."""

    cameras: int
    text_tokens: int
    chunk_size: int

    def prefix_len(self, spec: Pi05Spec) -> int:
        return self.cameras * spec.vision.patches + self.text_tokens


NAMED_SPECS: dict[str, Pi05Spec] = {
    # lerobot's pi05_base: PaliGemma 3B (SigLIP So400m + Gemma 2B) and a Gemma 300M action expert.
    "pi05": Pi05Spec(),
    # Tests: every part present, a few hundred thousand parameters.
    "tiny": Pi05Spec(
        vision=VisionSpec(width=32, depth=2, heads=2, mlp_dim=64, patch=8, image_size=32),
        vlm=GemmaSpec(width=48, depth=2, mlp_dim=96, heads=4, kv_heads=1, head_dim=16),
        expert=GemmaSpec(width=32, depth=2, mlp_dim=64, heads=4, kv_heads=1, head_dim=16),
        vocab_size=512,
        max_action_dim=8,
        chunk_size=10,
    ),
    # Profiling on a CPU: the real token counts (224 px, 256 patches per camera, 50 actions) with
    # narrower layers, sized so that prefix encoding and cache dominate a call as in the real model.
    "bench": Pi05Spec(
        vision=VisionSpec(width=192, depth=8, heads=3, mlp_dim=768, patch=14, image_size=224),
        vlm=GemmaSpec(width=384, depth=6, mlp_dim=1536, heads=6, kv_heads=1, head_dim=64),
        expert=GemmaSpec(width=256, depth=6, mlp_dim=1024, heads=4, kv_heads=1, head_dim=64),
        vocab_size=4096,
        max_action_dim=32,
        chunk_size=50,
    ),
}

# The paper's two serving configurations: the released one (three camera slots, the third masked;
# text padded to 200; ten flow steps) and the deployed one (two cameras, 64 tokens, five steps).
SERVING_CONFIGS: dict[str, dict] = {
    "released": {"cameras": 3, "text_tokens": 200, "steps": 10},
    "deployed": {"cameras": 2, "text_tokens": 64, "steps": 5},
}
