"""Export Grounding DINO (transformers' definition) from a local checkpoint to OpenVINO.

    edge-runtime export detector --checkpoint DIR --out DIR [--image-size 480 640] [--text-len 32]
    edge-runtime export detector --random-config tiny --out DIR   # random weights, for tests

Needs torch and transformers (the `export` extra); the runtime side (`grounding_dino.py`) needs
only OpenVINO and `tokenizers`. Shapes are static (the NPU needs them): one image size and one
padded text length, both recorded in `manifest.json`.

Three ops in transformers' forward have no OpenVINO conversion rule (aten::isin, cummax and
cummin in the phrase-mask builder, and special.logit in box refinement). During tracing they are
swapped for equivalent code made of supported ops; the exported graph computes the same masks and
boxes (checked against the PyTorch model in tests/test_grounding_dino.py).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

from ..app.progress import Stages

MANIFEST = "manifest.json"
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
SPECIAL_TOKENS = (101, 102, 1012, 1029)  # BERT's [CLS], [SEP], "." and "?": what the model splits on


def masks_and_positions(input_ids, special_tokens):
    """Same result as transformers' generate_masks_with_special_tokens_and_transfer_map, written with
    comparisons and reductions only (no isin/cummax/cummin)."""
    import torch

    batch, n = input_ids.shape
    special = (input_ids.unsqueeze(-1) == special_tokens.view(1, 1, -1)).any(-1)  # (B, N)
    idx = torch.arange(n, device=input_ids.device)
    j_le_i = idx.view(1, 1, n) <= idx.view(1, n, 1)  # [i, j]: j <= i
    j_ge_i = ~(idx.view(1, 1, n) < idx.view(1, n, 1))  # [i, j]: j >= i
    s = special.unsqueeze(1)  # (B, 1, N) over j
    prev = torch.where(j_le_i & s, idx.view(1, 1, n), torch.full((), -1, device=input_ids.device)).amax(-1)
    prev = torch.cat([prev.new_full((batch, 1), -1), prev[:, :-1]], dim=1)
    nxt = torch.where(j_ge_i & s, idx.view(1, 1, n), torch.full((), n, device=input_ids.device)).amin(-1)
    valid = (nxt != 0) & (nxt != n - 1) & (nxt != n)
    mask = (nxt.unsqueeze(2) == nxt.unsqueeze(1)) & valid.unsqueeze(1)
    mask = torch.eye(n, device=input_ids.device, dtype=torch.bool).unsqueeze(0) | mask
    pos = idx.view(1, n) - prev - 1
    pos = torch.where(valid, pos, torch.zeros_like(pos)).clamp(min=0).to(torch.long)
    return mask, pos


def _logit(x, eps=None):
    import torch

    if eps is not None:
        x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


@contextlib.contextmanager
def exportable_ops():
    """Swap the three unconvertible ops for their equivalents while tracing."""
    import torch
    import transformers.models.grounding_dino.modeling_grounding_dino as gd

    saved = (gd.generate_masks_with_special_tokens_and_transfer_map, torch.special.logit)
    gd.generate_masks_with_special_tokens_and_transfer_map = masks_and_positions
    torch.special.logit = _logit
    try:
        yield
    finally:
        gd.generate_masks_with_special_tokens_and_transfer_map, torch.special.logit = saved


def tiny_random_checkpoint(out: Path, seed: int = 0) -> Path:
    """A small random-weight Grounding DINO of the real architecture, plus a WordPiece tokenizer
    whose special ids match BERT's (the model splits phrases on those ids). No hub access."""
    import torch
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import (
        BertConfig,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        PreTrainedTokenizerFast,
        SwinConfig,
    )

    torch.manual_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    # transformers' configs take these through **kwargs; its stubs name only the declared ones
    backbone = SwinConfig(  # type: ignore[call-arg]
        embed_dim=24,
        depths=[1, 1, 1, 1],
        num_heads=[1, 1, 2, 2],
        window_size=7,
        image_size=224,
        out_features=["stage2", "stage3", "stage4"],
    )
    text = BertConfig(
        vocab_size=1100,
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        max_position_embeddings=64,
    )
    cfg = GroundingDinoConfig(  # type: ignore[call-arg]
        backbone_config=backbone,
        text_config=text,
        d_model=32,
        encoder_layers=1,
        decoder_layers=2,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        num_queries=20,
        num_feature_levels=3,
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=32,
        use_timm_backbone=False,
        use_pretrained_backbone=False,
    )
    GroundingDinoForObjectDetection(cfg).eval().save_pretrained(out)
    words = ["bottle", "mug", "box", "red", "cup", "knife", "glass", "the", "a"]
    vocab = {"[PAD]": 0, "[UNK]": 100, "[CLS]": 101, "[SEP]": 102, ".": 1012, "?": 1029}
    vocab.update({w: 200 + i for i, w in enumerate(words)})
    tok = Tokenizer(models.WordPiece(vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    tok.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[("[CLS]", 101), ("[SEP]", 102)]
    )
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="[PAD]", cls_token="[CLS]", sep_token="[SEP]", unk_token="[UNK]"
    )
    fast.save_pretrained(out)
    return out


def export(
    checkpoint: Path, out: Path, image_size=(480, 640), text_len: int = 32, progress: bool = False
) -> Path:
    """Convert the checkpoint to out/detector.xml (+ tokenizer files and the manifest); `progress`
    draws a bar on stderr, one tick per stage (load, convert, save)."""
    import openvino as ov
    import torch
    from transformers import AutoTokenizer, GroundingDinoForObjectDetection

    checkpoint = Path(checkpoint)
    if not (checkpoint / "config.json").is_file():
        raise FileNotFoundError(f"export detector: no config.json in {checkpoint}")
    ticks = Stages(3, "export detector", on=progress)
    model = GroundingDinoForObjectDetection.from_pretrained(checkpoint, local_files_only=True).eval()
    tokenizer = AutoTokenizer.from_pretrained(checkpoint, local_files_only=True)
    ticks.done("loaded")
    h, w = image_size
    enc = tokenizer(["bottle ."], padding="max_length", max_length=text_len, return_tensors="pt")
    example = {
        "pixel_values": torch.rand(1, 3, h, w),
        "input_ids": enc["input_ids"],
        "attention_mask": enc["attention_mask"],
        "token_type_ids": torch.zeros_like(enc["input_ids"]),
    }

    class Wrapped(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, pixel_values, input_ids, attention_mask, token_type_ids):
            o = self.m(
                pixel_values=pixel_values,
                input_ids=input_ids,
                attention_mask=attention_mask,
                token_type_ids=token_type_ids,
            )
            return o.logits, o.pred_boxes

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), exportable_ops():
        ov_model = ov.convert_model(Wrapped(model), example_input=example)
    ticks.done("converted")
    for port, name in zip(ov_model.outputs, ("logits", "pred_boxes"), strict=True):
        port.get_tensor().set_names({name})
    ov.save_model(ov_model, out / "detector.xml", compress_to_fp16=False)
    tokenizer.save_pretrained(out)
    ticks.done("saved")
    ticks.close()
    manifest = {
        "kind": "grounding-dino",
        "source": str(checkpoint),
        "image_size": [h, w],
        "text_len": text_len,
        "mean": IMAGE_MEAN,
        "std": IMAGE_STD,
        "num_queries": int(model.config.num_queries),
        "inputs": ["pixel_values", "input_ids", "attention_mask", "token_type_ids"],
        "outputs": ["logits", "pred_boxes"],
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return out
