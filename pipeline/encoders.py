"""The frozen encoders: a timm ViT (patch 16, 224) for images, the CLIP text tower for instructions.

Weights come from the hub cache, a local file/directory, or an explicit random init (seeded, so a random encoder
is reproducible and its checksum verifiable). There is no silent fallback: missing weights are an error that
says how to provide them. `identity` records what was loaded; `load_encoders(identity)` rebuilds and verifies it.
"""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path

import torch
from torch import nn

from common.devices import resolve_device
from common.errors import ConfigError, UserError
from pipeline import tiny_encoders  # noqa: F401  (registers the tiny test/demo ViT with timm)
from pipeline.preprocess import IMAGE_SIZE, PATCH_SIZE

IMAGE_ENCODER_DEFAULT = "vit_base_patch16_224.mae"
TEXT_ENCODER_DEFAULT = "openai/clip-vit-base-patch32"
RANDOM_SEED = 0


class EncoderWeightsNotFound(UserError, RuntimeError):
    """Pretrained weights were asked for but cannot be found."""


class EncoderMismatchError(UserError, RuntimeError):
    """Loaded weights differ from the ones a cache or checkpoint was made with."""


COMPUTE_DTYPES = ("auto", "float32", "bfloat16", "float16")  # the encoders' compute dtypes, by torch name


def resolve_dtype(dtype: str, device: torch.device) -> torch.dtype:
    """'auto' = bfloat16 on CUDA, float32 on a CPU: decided by the device type alone, so the same command
    builds the same cache on every machine of that type (a CPU's bf16 support varies from machine to machine)."""
    if dtype == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    if dtype not in COMPUTE_DTYPES:
        raise ConfigError(f"unknown dtype {dtype!r} ({', '.join(COMPUTE_DTYPES)})")
    return getattr(torch, dtype)


def weights_checksum(module: nn.Module) -> str:
    """sha256 over the state dict (names and raw bytes, sorted): identical however the weights were loaded."""
    h = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return "sha256:" + h.hexdigest()


@contextlib.contextmanager
def _seeded(seed: int):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


class ImageEncoder:
    """Frozen timm ViT: (N, 3, 224, 224) normalized images -> (N, 1 + 196, D) tokens after the final norm."""

    def __init__(self, model: nn.Module, identity: dict, device: torch.device, dtype: torch.dtype):
        self.model = model.eval().requires_grad_(False).to(device)
        self.identity, self.device, self.dtype = identity, device, dtype
        self.token_dim = identity["token_dim"]
        self.num_tokens = identity["num_tokens"]

    @torch.inference_mode()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        images = images.to(self.device, non_blocking=True)
        with torch.autocast(self.device.type, dtype=self.dtype, enabled=self.dtype != torch.float32):
            tokens = self.model.forward_features(images)
        return tokens.float()


class TextEncoder:
    """Frozen CLIP text tower with projection: instructions -> (n, E) `text_embeds`."""

    def __init__(self, model: nn.Module, tokenizer, identity: dict, device: torch.device):
        self.model, self.tokenizer = model.eval().requires_grad_(False).to(device), tokenizer
        self.identity, self.device = identity, device
        self.dim = identity["dim"]

    @torch.inference_mode()
    def encode(self, texts: list[str]) -> torch.Tensor:
        batch = self.tokenizer(texts, padding=True, truncation=True, return_tensors="pt").to(self.device)
        return self.model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]).text_embeds.float()


def load_image_encoder(name: str = IMAGE_ENCODER_DEFAULT, weights: Path | None = None, random: bool = False,
                       device: str | torch.device = "cpu", dtype: str | torch.dtype = "float32") -> ImageEncoder:
    import timm

    device = resolve_device(device) if isinstance(device, str) else device
    dtype = resolve_dtype(dtype, device) if isinstance(dtype, str) else dtype
    if random and weights is not None:
        raise ConfigError("--random-weights and --image-weights exclude each other")
    if random:
        with _seeded(RANDOM_SEED):
            model = timm.create_model(name, pretrained=False, num_classes=0)
        source, file = "random", None
    elif weights is not None:
        from safetensors.torch import load_file

        weights = Path(weights).resolve()
        if not weights.is_file():
            raise EncoderWeightsNotFound(f"--image-weights {weights}: no such file")
        model = timm.create_model(name, pretrained=False, num_classes=0)
        missing, unexpected = model.load_state_dict(load_file(weights), strict=False)
        if missing or unexpected:
            raise EncoderMismatchError(f"{weights} does not fit timm model {name!r}: "
                                       f"missing {missing[:5]}, unexpected {unexpected[:5]}")
        source, file = "file", str(weights)
    else:
        try:
            model = timm.create_model(name, pretrained=True, num_classes=0)
        except Exception as e:  # no network and no hub cache, or an unknown name
            raise EncoderWeightsNotFound(
                f"cannot load pretrained weights for timm model {name!r} ({type(e).__name__}: {e}). Provide them: "
                f"run once on a connected machine so the Hugging Face cache holds timm/{name} (or copy that "
                f"cache here), or pass --image-weights FILE.safetensors; --random-weights only for smoke runs."
            ) from e
        source, file = "hub", None
    _check_vit(model, name)
    identity = {"name": name, "source": source, "file": file, "checksum": weights_checksum(model),
                "token_dim": int(model.embed_dim), "num_tokens": int(model.patch_embed.num_patches + 1)}
    return ImageEncoder(model, identity, device, dtype)


def _check_vit(model: nn.Module, name: str) -> None:
    patch = getattr(getattr(model, "patch_embed", None), "patch_size", None)
    size = getattr(getattr(model, "patch_embed", None), "img_size", None)
    if tuple(patch or ()) != (PATCH_SIZE, PATCH_SIZE) or tuple(size or ()) != (IMAGE_SIZE, IMAGE_SIZE):
        raise ConfigError(f"{name!r}: need a ViT with patch {PATCH_SIZE} at {IMAGE_SIZE}, got patch {patch} "
                          f"size {size}")
    if getattr(model, "num_prefix_tokens", None) != 1:
        raise ConfigError(f"{name!r}: need exactly one prefix (CLS) token, got {model.num_prefix_tokens}")


def load_text_encoder(name: str = TEXT_ENCODER_DEFAULT, random: bool = False,
                      device: str | torch.device = "cpu") -> TextEncoder:
    from transformers import AutoTokenizer, CLIPTextConfig, CLIPTextModelWithProjection
    from transformers.utils import logging

    logging.disable_progress_bar()  # one bar per 37-tensor load is noise in a cache log
    device = resolve_device(device) if isinstance(device, str) else device
    local = Path(name).is_dir()
    name = str(Path(name).resolve()) if local else name
    try:
        tokenizer = AutoTokenizer.from_pretrained(name)
        if random:
            with _seeded(RANDOM_SEED):
                model = CLIPTextModelWithProjection(CLIPTextConfig.from_pretrained(name))
        else:
            model = CLIPTextModelWithProjection.from_pretrained(name)
    except OSError as e:
        raise EncoderWeightsNotFound(
            f"cannot load the CLIP text encoder {name!r} ({e}). Provide it: a directory written by "
            f"save_pretrained (model + tokenizer), or run once on a connected machine so the Hugging Face cache "
            f"holds {TEXT_ENCODER_DEFAULT}. Random weights still need a local config and tokenizer."
        ) from e
    identity = {"name": name, "source": "random" if random else ("dir" if local else "hub"),
                "checksum": weights_checksum(model), "dim": int(model.config.projection_dim)}
    return TextEncoder(model, tokenizer, identity, device)


def load_encoders(identity: dict, device: str | torch.device = "cpu", dtype: str | torch.dtype = "auto",
                  image_weights: Path | None = None, text_encoder: str | None = None,
                  ) -> tuple[ImageEncoder, TextEncoder]:
    """Rebuild the encoders a cache/checkpoint names (`{"image": ..., "text": ...}`) and verify their weights.
    `image_weights` / `text_encoder` stand in for the recorded weights file / text encoder when those have moved
    (another machine); the recorded checksums still decide."""
    img, txt = identity["image"], identity["text"]
    if image_weights is None and img.get("file") and not Path(img["file"]).is_file():
        raise EncoderWeightsNotFound(f"the image-encoder weights were recorded at {img['file']}, which does not "
                                     f"exist here; pass --image-weights FILE with the same weights (its checksum "
                                     f"is checked)")
    if text_encoder is None and txt["source"] == "dir" and not Path(txt["name"]).is_dir():
        raise EncoderWeightsNotFound(f"the text encoder was recorded at {txt['name']}, which does not exist here; "
                                     f"pass --text-encoder DIR with the same save_pretrained directory (its "
                                     f"checksum is checked)")
    image = load_image_encoder(img["name"], weights=image_weights or img.get("file"),
                               random=img["source"] == "random", device=device, dtype=dtype)
    text = load_text_encoder(text_encoder or txt["name"], random=txt["source"] == "random", device=image.device)
    for kind, want, got in (("image", img, image.identity), ("text", txt, text.identity)):
        if want["checksum"] != got["checksum"]:
            raise EncoderMismatchError(
                f"{kind} encoder {want['name']!r} ({want['source']}): loaded weights {got['checksum'][:19]}... "
                f"differ from {want['checksum'][:19]}... recorded in the cache/checkpoint; the policy was trained "
                f"on other features. Provide the original weights.")
    return image, text
