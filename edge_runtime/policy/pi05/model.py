"""pi0.5 in PyTorch, written for export: three pure functions of tensors, no cache objects.

The module tree and parameter names follow lerobot's `PI05Pytorch` so that a lerobot
`model.safetensors` loads into it strictly (see `checkpoint.py`). The math follows openpi/lerobot:
- prefix: SigLIP patches -> linear projector, and token embeddings scaled by sqrt(width);
  bidirectional attention among valid prefix positions; RoPE positions count valid positions only;
- suffix: `chunk` noisy actions projected to the expert width; the flow time enters through a
  sinusoid -> two-layer SiLU MLP -> adaptive RMS norms (scale, shift, gate) in every expert layer;
- each expert layer attends to [prefix K/V (cached) ; its own K/V]; the velocity is read from the
  suffix positions; Euler integration runs from t=1 (noise) to t=0.

The split for deployment is `embed_prefix` (encode), `prefix_cache` (cache) and `denoise`
(one flow step). Only the deployment graphs avoid lerobot's extra work: the last VLM layer's
attention output and MLP, which no action depends on, are not computed.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .config import GemmaSpec, Pi05Spec, VisionSpec

MASKED_SCORE = -3.0e4  # replaces scores of masked keys: exp() is exactly 0 in float32 and no inf in float16


class _Holder(nn.Module):
    """A named level of the module tree (lerobot's names have several of them)."""

    def __init__(self, **children: nn.Module) -> None:
        super().__init__()
        for name, child in children.items():
            setattr(self, name, child)

    def __getattr__(self, name: str) -> Any:  # its children are set by name: no static type to give
        return super().__getattr__(name)


def _gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    return F.gelu(x, approximate="tanh")


class RMSNorm(nn.Module):
    """Gemma RMS norm with (1 + weight); adaptive when `cond_dim` is set (pi0.5's expert)."""

    def __init__(self, dim: int, eps: float, cond_dim: int | None = None) -> None:
        super().__init__()
        self.eps = eps
        if cond_dim is None:
            self.weight = nn.Parameter(torch.zeros(dim))
            self.dense = None
        else:
            self.dense = nn.Linear(cond_dim, 3 * dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None):
        normed = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps)
        if self.dense is None:
            return normed * (1.0 + self.weight), None
        scale, shift, gate = self.dense(cond)[:, None, :].chunk(3, dim=-1)
        return normed * (1.0 + scale) + shift, gate


class GemmaAttention(nn.Module):
    def __init__(self, width: int, spec: GemmaSpec) -> None:
        super().__init__()
        self.heads, self.kv_heads, self.head_dim = spec.heads, spec.kv_heads, spec.head_dim
        self.q_proj = nn.Linear(width, spec.heads * spec.head_dim, bias=False)
        self.k_proj = nn.Linear(width, spec.kv_heads * spec.head_dim, bias=False)
        self.v_proj = nn.Linear(width, spec.kv_heads * spec.head_dim, bias=False)
        self.o_proj = nn.Linear(spec.heads * spec.head_dim, width, bias=False)


class GemmaMLP(nn.Module):
    def __init__(self, width: int, mlp_dim: int) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(width, mlp_dim, bias=False)
        self.up_proj = nn.Linear(width, mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(_gelu_tanh(self.gate_proj(x)) * self.up_proj(x))


class GemmaLayer(nn.Module):
    def __init__(self, spec: GemmaSpec, eps: float, adaptive: bool) -> None:
        super().__init__()
        cond = spec.width if adaptive else None
        self.input_layernorm = RMSNorm(spec.width, eps, cond)
        self.self_attn = GemmaAttention(spec.width, spec)
        self.post_attention_layernorm = RMSNorm(spec.width, eps, cond)
        self.mlp = GemmaMLP(spec.width, spec.mlp_dim)


class GemmaStack(nn.Module):
    def __init__(self, spec: GemmaSpec, eps: float, adaptive: bool, vocab: int | None) -> None:
        super().__init__()
        if vocab is not None:
            self.embed_tokens = nn.Embedding(vocab, spec.width)
        self.layers = nn.ModuleList(GemmaLayer(spec, eps, adaptive) for _ in range(spec.depth))
        self.norm = RMSNorm(spec.width, eps, spec.width if adaptive else None)


class SiglipLayer(nn.Module):
    def __init__(self, spec: VisionSpec, eps: float) -> None:
        super().__init__()
        w = spec.width
        self.layer_norm1 = nn.LayerNorm(w, eps=eps)
        self.self_attn = _Holder(
            k_proj=nn.Linear(w, w), v_proj=nn.Linear(w, w), q_proj=nn.Linear(w, w), out_proj=nn.Linear(w, w)
        )
        self.layer_norm2 = nn.LayerNorm(w, eps=eps)
        self.mlp = _Holder(fc1=nn.Linear(w, spec.mlp_dim), fc2=nn.Linear(spec.mlp_dim, w))
        self.heads = spec.heads

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, w = x.shape
        hd = w // self.heads
        h = self.layer_norm1(x)
        a = self.self_attn
        q, k, v = (p(h).view(b, n, self.heads, hd).transpose(1, 2) for p in (a.q_proj, a.k_proj, a.v_proj))
        att = torch.softmax((q @ k.transpose(-1, -2)) * hd**-0.5, dim=-1) @ v
        x = x + a.out_proj(att.transpose(1, 2).reshape(b, n, w))
        return x + self.mlp.fc2(_gelu_tanh(self.mlp.fc1(self.layer_norm2(x))))


class SiglipVision(nn.Module):
    def __init__(self, spec: VisionSpec, eps: float) -> None:
        super().__init__()
        self.embeddings = _Holder(
            patch_embedding=nn.Conv2d(3, spec.width, spec.patch, stride=spec.patch),
            position_embedding=nn.Embedding(spec.patches, spec.width),
        )
        self.encoder = _Holder(layers=nn.ModuleList(SiglipLayer(spec, eps) for _ in range(spec.depth)))
        self.post_layernorm = nn.LayerNorm(spec.width, eps=eps)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = self.embeddings.patch_embedding(pixels).flatten(2).transpose(1, 2)
        x = x + self.embeddings.position_embedding.weight[None]
        for layer in self.encoder.layers:
            x = layer(x)
        return self.post_layernorm(x)


def _rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    rotated = torch.cat((-x[..., half:], x[..., :half]), dim=-1)
    return x * cos + rotated * sin


def split_f16(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """values = hi + lo with hi exact in float16, so FP16 weight compression keeps phases accurate.

    A rotary or flow-time frequency multiplies positions up to ~1000 (or rates up to ~1600): one
    float16 rounding of the frequency would shift the phase by tenths of a radian. The remainder
    `lo` is small, so its own float16 rounding costs ~1e-7 of the product.
    """
    hi = values.to(torch.float16).to(torch.float32)
    return hi, (values - hi.to(values.dtype)).to(torch.float32)


def rope_frequencies(head_dim: int) -> torch.Tensor:
    return 1.0 / (10000.0 ** (torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim))


def _rope_tables(
    positions: torch.Tensor, freq: tuple[torch.Tensor, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin of shape (B, 1, L, head_dim) for RoPE with theta 10000 (Gemma)."""
    p = positions.to(torch.float32)[..., None]
    angles = p * freq[0] + p * freq[1]
    emb = torch.cat((angles, angles), dim=-1)[:, None]
    return emb.cos(), emb.sin()


def _attend(q, k, v, allowed: torch.Tensor, kv_heads: int) -> torch.Tensor:
    """q (B,H,Lq,D), k/v (B,Hkv,Lk,D), allowed (B,1,Lq,Lk) bool -> (B,Lq,H*D)."""
    b, h, lq, d = q.shape
    rep = h // kv_heads
    k = k.repeat_interleave(rep, dim=1)
    v = v.repeat_interleave(rep, dim=1)
    scores = (q @ k.transpose(-1, -2)) * d**-0.5
    scores = torch.where(allowed, scores, torch.full_like(scores, MASKED_SCORE))
    return (torch.softmax(scores, dim=-1) @ v).transpose(1, 2).reshape(b, lq, h * d)


def time_frequencies(spec: Pi05Spec) -> torch.Tensor:
    """2*pi / period for the sinusoidal flow-time embedding (float64, as openpi computes it)."""
    fraction = torch.linspace(0.0, 1.0, spec.expert.width // 2, dtype=torch.float64)
    period = spec.min_period * (spec.max_period / spec.min_period) ** fraction
    return 2.0 * math.pi / period


class Pi05Model(nn.Module):
    """pi0.5 with lerobot's parameter names; `sample_actions` is the eager reference."""

    # f16 hi/lo splits of the frequency tables, registered as buffers
    time_freq_hi: torch.Tensor
    time_freq_lo: torch.Tensor
    rope_freq_hi: torch.Tensor
    rope_freq_lo: torch.Tensor

    def __init__(self, spec: Pi05Spec) -> None:
        super().__init__()
        self.spec = spec
        paligemma_model = _Holder(
            vision_tower=_Holder(vision_model=SiglipVision(spec.vision, spec.vision_eps)),
            multi_modal_projector=_Holder(linear=nn.Linear(spec.vision.width, spec.vlm.width)),
            language_model=GemmaStack(spec.vlm, spec.rms_eps, adaptive=False, vocab=spec.vocab_size),
        )
        self.paligemma_with_expert = _Holder(
            paligemma=_Holder(model=paligemma_model),
            gemma_expert=_Holder(model=GemmaStack(spec.expert, spec.rms_eps, adaptive=True, vocab=None)),
        )
        w = spec.expert.width
        self.action_in_proj = nn.Linear(spec.max_action_dim, w)
        self.action_out_proj = nn.Linear(w, spec.max_action_dim)
        self.time_mlp_in = nn.Linear(w, w)
        self.time_mlp_out = nn.Linear(w, w)
        for name, values in (
            ("time_freq", time_frequencies(spec)),
            ("rope_freq", rope_frequencies(spec.vlm.head_dim)),
        ):
            hi, lo = split_f16(values)
            self.register_buffer(f"{name}_hi", hi, persistent=False)
            self.register_buffer(f"{name}_lo", lo, persistent=False)

    @property
    def _pg(self) -> Any:  # a tree of `_Holder`s named as lerobot names it
        return self.paligemma_with_expert.paligemma.model

    @property
    def _expert(self) -> Any:
        return self.paligemma_with_expert.gemma_expert.model

    def embed_prefix(self, images: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """images (B, C, 3, H, W) in [-1, 1], tokens (B, T) int -> prefix (B, C*P + T, width)."""
        b, c = images.shape[:2]
        feats = self._pg.vision_tower.vision_model(images.flatten(0, 1))
        feats = self._pg.multi_modal_projector.linear(feats).reshape(b, c * feats.shape[1], -1)
        lm = self._pg.language_model
        lang = lm.embed_tokens(tokens) * self.spec.vlm.width**0.5
        return torch.cat((feats, lang), dim=1)

    def prefix_cache(
        self, prefix: torch.Tensor, prefix_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """prefix (B, L, W), prefix_mask (B, L) bool -> K, V of shape (layers, B, kv_heads, L, head_dim)."""
        s = self.spec.vlm
        b, n, _ = prefix.shape
        positions = torch.cumsum(prefix_mask.to(torch.int64), dim=1) - 1
        cos, sin = _rope_tables(positions, (self.rope_freq_hi, self.rope_freq_lo))
        allowed = (prefix_mask[:, None, :] & prefix_mask[:, :, None])[:, None]
        keys, values = [], []
        x = prefix
        layers = self._pg.language_model.layers
        for i, layer in enumerate(layers):
            h, _ = layer.input_layernorm(x)
            a = layer.self_attn
            k = _rope(a.k_proj(h).view(b, n, s.kv_heads, s.head_dim).transpose(1, 2), cos, sin)
            v = a.v_proj(h).view(b, n, s.kv_heads, s.head_dim).transpose(1, 2)
            keys.append(k)
            values.append(v)
            if i == len(layers) - 1:
                break  # nothing downstream reads the last layer's output
            q = _rope(a.q_proj(h).view(b, n, s.heads, s.head_dim).transpose(1, 2), cos, sin)
            x = x + a.o_proj(_attend(q, k, v, allowed, s.kv_heads))
            h, _ = layer.post_attention_layernorm(x)
            x = x + layer.mlp(h)
        return torch.stack(keys), torch.stack(values)

    def time_condition(self, t: torch.Tensor) -> torch.Tensor:
        t = t.to(torch.float32)[:, None]
        arg = t * self.time_freq_hi[None] + t * self.time_freq_lo[None]
        emb = torch.cat((torch.sin(arg), torch.cos(arg)), dim=-1)
        return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb))))

    def denoise(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        keys: torch.Tensor,
        values: torch.Tensor,
        prefix_mask: torch.Tensor,
    ) -> torch.Tensor:
        """One flow step: the velocity at (x_t, t) given the prefix cache. x_t (B, chunk, A), t (B,)."""
        s = self.spec.expert
        b, n, _ = x_t.shape
        cond = self.time_condition(t)
        x = self.action_in_proj(x_t)
        offset = prefix_mask.to(torch.int64).sum(dim=1, keepdim=True)
        positions = offset + torch.arange(n, dtype=torch.int64)[None]
        cos, sin = _rope_tables(positions, (self.rope_freq_hi, self.rope_freq_lo))
        allowed = torch.cat((prefix_mask, torch.ones(b, n, dtype=torch.bool)), dim=1)[:, None, None, :]
        allowed = allowed.expand(b, 1, n, allowed.shape[-1])
        for i, layer in enumerate(self._expert.layers):
            h, gate = layer.input_layernorm(x, cond)
            a = layer.self_attn
            q = _rope(a.q_proj(h).view(b, n, s.heads, s.head_dim).transpose(1, 2), cos, sin)
            k = _rope(a.k_proj(h).view(b, n, s.kv_heads, s.head_dim).transpose(1, 2), cos, sin)
            v = a.v_proj(h).view(b, n, s.kv_heads, s.head_dim).transpose(1, 2)
            k = torch.cat((keys[i], k), dim=2)
            v = torch.cat((values[i], v), dim=2)
            x = x + a.o_proj(_attend(q, k, v, allowed, s.kv_heads)) * gate
            h, gate = layer.post_attention_layernorm(x, cond)
            x = x + layer.mlp(h) * gate
        x, _ = self._expert.norm(x, cond)
        return self.action_out_proj(x)

    @torch.no_grad()
    def sample_actions(
        self,
        images: torch.Tensor,
        image_mask: torch.Tensor,
        tokens: torch.Tensor,
        token_mask: torch.Tensor,
        noise: torch.Tensor,
        steps: int = 10,
    ) -> torch.Tensor:
        """Eager reference: encode, cache, then `steps` Euler steps from t=1 to t=0."""
        prefix = self.embed_prefix(images, tokens)
        mask = prefix_mask(image_mask, token_mask, self.spec.vision.patches)
        keys, values = self.prefix_cache(prefix, mask)
        x, dt = noise, -1.0 / steps
        for step in range(steps):
            t = torch.full((x.shape[0],), 1.0 + step * dt, dtype=torch.float32)
            x = x + dt * self.denoise(x, t, keys, values, mask)
        return x


def prefix_mask(image_mask: torch.Tensor, token_mask: torch.Tensor, patches: int) -> torch.Tensor:
    """(B, C) camera validity and (B, T) token validity -> (B, C*patches + T) prefix validity."""
    return torch.cat((image_mask.bool().repeat_interleave(patches, dim=1), token_mask.bool()), dim=1)
