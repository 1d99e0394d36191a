"""Parameter counts: the trainable network per module, and the frozen encoders from their real architectures
built on the meta device (no weights, no network)."""

from __future__ import annotations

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
