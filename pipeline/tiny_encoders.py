"""Tiny random encoders that need no download: for tests, smoke runs and the CPU demo.

Real runs use the pretrained MAE ViT-B/16 and CLIP ViT-B/32; these exist so the real loading code paths
(a timm model from a safetensors file, a CLIP text model from a save_pretrained directory) run offline."""

from __future__ import annotations

from pathlib import Path

import torch
from timm.models import build_model_with_cfg, generate_default_cfgs, register_model
from timm.models.vision_transformer import VisionTransformer

TINY_VIT = "vit_micro_patch16_224"
default_cfgs = generate_default_cfgs({TINY_VIT: {"num_classes": 0, "input_size": (3, 224, 224)}})


@register_model
def vit_micro_patch16_224(pretrained: bool = False, **kwargs) -> VisionTransformer:
    """A 2-block, 64-wide ViT with the token layout of ViT-B/16 (CLS + 14x14 patches)."""
    args = dict(img_size=224, patch_size=16, embed_dim=64, depth=2, num_heads=2, mlp_ratio=2.0, num_classes=0)
    return build_model_with_cfg(VisionTransformer, TINY_VIT, pretrained, **{**args, **kwargs})


def _byte_vocab() -> dict[str, int]:
    """CLIP's byte-level BPE alphabet (every byte, alone and word-final) with no merges: every text encodes."""
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    chars = list(bytes_to_unicode().values())
    tokens = chars + [c + "</w>" for c in chars] + ["<|startoftext|>", "<|endoftext|>"]
    return {t: i for i, t in enumerate(tokens)}


def save_tiny_encoders(out_dir: Path, seed: int = 0) -> dict[str, Path]:
    """Write `image.safetensors` (tiny ViT) and `text/` (tiny CLIP text tower + tokenizer) under out_dir."""
    from safetensors.torch import save_file
    from timm import create_model
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer
    from transformers.utils import logging

    logging.disable_progress_bar()

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        vit = create_model(TINY_VIT)
        vocab = _byte_vocab()
        config = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                num_attention_heads=2, max_position_embeddings=77, projection_dim=32,
                                bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                                pad_token_id=vocab["<|endoftext|>"])
        text = CLIPTextModelWithProjection(config)
    image_path = out_dir / "image.safetensors"
    save_file({k: v.contiguous() for k, v in vit.state_dict().items()}, str(image_path))
    text_dir = out_dir / "text"
    text.save_pretrained(text_dir)
    CLIPTokenizer(vocab=vocab, merges=[]).save_pretrained(text_dir)
    return {"image": image_path, "text": text_dir}
