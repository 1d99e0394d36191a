"""Parameter counts: the trainable network per module, and the frozen encoders from their real architectures
built on the meta device (no weights, no network); `accounting`: readings of the paper's larger counts
(docs/REPRODUCING.md, "Parameter count")."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch
from torch import nn

from .config import WorldDiTConfig
from .worlddit import WorldDiT

PAPER = {"trainable": 135_107_000, "total": 399_084_000}
IMAGE_ENCODER = "vit_base_patch16_224.mae"


def _count(params) -> int:
    return sum(p.numel() for p in params)


def trainable_counts(config: WorldDiTConfig) -> dict[str, int]:
    """Per top-level module of WorldDiT; its loose parameters (registers, embeddings) as "embeddings"."""
    with torch.device("meta"):
        net = WorldDiT(config)
    counts = {name: _count(m.parameters()) for name, m in net.named_children()}
    counts["embeddings"] = _count(net.parameters(recurse=False))
    return counts


def frozen_counts(image_encoder: str = IMAGE_ENCODER) -> dict[str, int]:
    """The frozen encoders inference uses: the timm image ViT (no head) and the CLIP ViT-B/32 text tower with
    its projection (CLIPTextConfig defaults)."""
    import timm
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    with torch.device("meta"):
        image: nn.Module = timm.create_model(image_encoder, pretrained=False)
        text: nn.Module = CLIPTextModelWithProjection(CLIPTextConfig())
    return {f"image_encoder ({image_encoder})": _count(image.parameters()),
            "text_encoder (CLIP ViT-B/32 text + projection)": _count(text.parameters())}


def param_report(config: WorldDiTConfig) -> dict[str, Any]:
    """{"trainable", "frozen", "total", "modules": name -> count (trainable then frozen), "frozen_modules",
    "paper"}."""
    trainable, frozen = trainable_counts(config), frozen_counts()
    n_train, n_frozen = sum(trainable.values()), sum(frozen.values())
    return {"trainable": n_train, "frozen": n_frozen, "total": n_train + n_frozen,
            "modules": {**trainable, **frozen}, "frozen_modules": sorted(frozen), "paper": PAPER}


def format_report(report: dict[str, Any]) -> str:
    """The report as a table, beside the paper's counts."""
    def m(n: int) -> str:
        return f"{n / 1e6:10.3f}M"

    frozen = set(report["frozen_modules"])
    width = max(len(k) for k in report["modules"]) + 2
    lines = [f"{'module':<{width}}{'params':>11}  kind", "-" * (width + 19)]
    lines += [f"{name:<{width}}{m(n)}  {'frozen' if name in frozen else 'trainable'}"
              for name, n in report["modules"].items()]
    paper = report["paper"]
    lines += ["-" * (width + 19),
              f"{'':<{width}}{'ours':>11}{'paper':>12}",
              f"{'trainable':<{width}}{m(report['trainable'])}{m(paper['trainable'])}",
              f"{'frozen':<{width}}{m(report['frozen'])}{m(paper['total'] - paper['trainable'])}",
              f"{'total':<{width}}{m(report['total'])}{m(paper['total'])}",
              "paper frozen = full CLIP ViT-B/32 (visual tower too) + MAE with decoder; we count only what "
              "inference runs."]
    return "\n".join(lines)


# The MAE decoder the paper's frozen count includes (He et al., "Masked Autoencoders Are Scalable Vision
# Learners": the ViT-B default is 8 blocks of width 512 with 16 heads, predicting a patch's pixels).
MAE_DECODER = {"width": 512, "depth": 8, "heads": 16}


def mae_decoder_count(encoder_width: int = 768, tokens: int = 197, patch: int = 16) -> int:
    """The MAE decoder: embedding, mask token, one position embedding per token, blocks, norm, pixel head."""
    from timm.models.vision_transformer import Block

    w = MAE_DECODER["width"]
    with torch.device("meta"):
        blocks = [Block(w, MAE_DECODER["heads"], 4.0, qkv_bias=True) for _ in range(MAE_DECODER["depth"])]
        layers = nn.ModuleList([nn.Linear(encoder_width, w), *blocks, nn.LayerNorm(w), nn.Linear(w, patch * patch * 3)])
    return _count(layers.parameters()) + w + tokens * w


def accounting(config: WorldDiTConfig) -> list[tuple[str, int, int]]:
    """Where the paper's counts could come from: (what, our count, the paper's count) rows, each built from
    this code's modules. Only the first row is built; the others are readings of the paper we do not follow."""
    from transformers import CLIPConfig, CLIPModel

    built = sum(trainable_counts(config).values())
    with torch.device("meta"):
        net = WorldDiT(config)
        clip = CLIPModel(CLIPConfig())
    blocks = [b.adaLN_modulation[-1] for b in net.blocks]
    heads = [h.adaLN_modulation[-1] for h in (net.action_head, getattr(net, "rgb_head", None)) if h is not None]
    per_block = _count(net.blocks[0].adaLN_modulation.parameters())
    wider = sum(m.out_features * m.in_features for m in blocks + heads)  # the extra input columns of a 2H input
    deeper = sum(trainable_counts(replace(config, depth=config.depth + 1)).values())
    image = frozen_counts()[f"image_encoder ({IMAGE_ENCODER})"]
    frozen = _count(clip.parameters()) + image + mae_decoder_count()
    paper_trainable, paper_frozen = PAPER["trainable"], PAPER["total"] - PAPER["trainable"]
    return [("trainable, as built (docs/DESIGN.md)", built, paper_trainable),
            ("  if actions and RGB had their own adaLN modulation per block", built + config.depth * per_block,
             paper_trainable),
            ("  if adaLN were fed a 2H-wide conditioning vector (blocks and heads)", built + wider, paper_trainable),
            (f"  if the backbone had depth {config.depth + 1}", deeper, paper_trainable),
            ("frozen, full CLIP ViT-B/32 (both towers) + MAE ViT-B/16 with its decoder", frozen, paper_frozen)]


def format_accounting(rows: list[tuple[str, int, int]]) -> str:
    width = max(len(r[0]) for r in rows) + 2
    lines = [f"{'':<{width}}{'ours':>11}{'paper':>11}"]
    lines += [f"{what:<{width}}{n / 1e6:10.3f}M{paper / 1e6:10.3f}M" for what, n, paper in rows]
    return "\n".join(lines)
