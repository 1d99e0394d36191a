"""The frozen encoders: a timm ViT (patch 16, 224) for images, the CLIP text tower for instructions.

Weights come from the hub cache, a local file/directory, or an explicit random init (seeded, so a random encoder
is reproducible and its checksum verifiable). There is no silent fallback: missing weights are an error that
says how to provide them. `identity` records what was loaded; `load_encoders(identity)` rebuilds and verifies it.

Nothing loaded runs code of its own: transformers is called with `trust_remote_code=False` on concrete CLIP
classes (never an Auto class that an `auto_map` could redirect), a text-encoder folder that asks for custom code
is refused, weights are safetensors only, and names are checked before anything is loaded: a timm name must be
one of timm's registered models (no `hf-hub:` or `local-dir:` schemes), a text encoder a folder holding the
expected files or a plain `owner/name` hub id. A folder's config is checked against its weights file's size
before the model is built, so a few-KB config cannot make the loader allocate gigabytes.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
from pathlib import Path

import torch
from torch import nn

from common.devices import resolve_device
from common.errors import ConfigError, UserError
from common.files import read_json_object
from pipeline import tiny_encoders  # noqa: F401  (registers the tiny test/demo ViT with timm)
from pipeline.preprocess import IMAGE_SIZE, PATCH_SIZE

IMAGE_ENCODER_DEFAULT = "vit_base_patch16_224.mae"
TEXT_ENCODER_DEFAULT = "openai/clip-vit-base-patch32"
RANDOM_SEED = 0


class EncoderWeightsNotFound(UserError, RuntimeError):
    """Pretrained weights were asked for but cannot be found."""


class EncoderMismatchError(UserError, RuntimeError):
    """Loaded weights differ from the ones a cache or checkpoint was made with."""


class EncoderNameError(UserError, ValueError):
    """An encoder name, folder or recorded identity that is refused before anything is loaded."""


HUB_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,95}/[A-Za-z0-9][A-Za-z0-9_.-]{0,95}")
TEXT_CONFIG_TYPES = ("clip_text_model", "clip")  # a CLIP text tower's config, alone or inside a full CLIP config
TOKENIZER_FILES = (("tokenizer.json",), ("vocab.json", "merges.txt"))  # either set loads a CLIP tokenizer
TEXT_WEIGHTS = "model.safetensors"
# A folder's model (float32 parameters) may be at most this multiple of its weights file (float16 files hold
# half) plus the slack, checked on the meta device before any memory is allocated; random weights have no
# file, so only the cap bounds them.
WEIGHTS_FILE_FACTOR, WEIGHTS_SLACK_BYTES, RANDOM_MAX_BYTES = 2, 16 << 20, 4 << 30
IMAGE_SOURCES, TEXT_SOURCES = ("hub", "file", "random"), ("hub", "dir", "random")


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
    check_image_name(name)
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
        try:
            missing, unexpected = model.load_state_dict(load_file(weights), strict=False)
        except Exception as e:  # safetensors' error for a file that is none, torch's for a tensor's shape
            raise EncoderMismatchError(f"{weights}: not safetensors weights of timm model {name!r} "
                                       f"({type(e).__name__}: {str(e)[:200]})") from None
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


def check_image_name(name: str) -> None:
    """A timm model registered in this process: no hub schemes (`hf-hub:`, `local-dir:`), which would fetch a
    config and weights the name alone does not pin."""
    import timm

    if not isinstance(name, str) or ":" in name or not timm.is_model(name):
        raise EncoderNameError(f"image encoder {name!r}: not a registered timm model name (e.g. "
                               f"{IMAGE_ENCODER_DEFAULT}); hub schemes such as hf-hub: are not loaded")


def check_text_folder(folder: Path, random: bool) -> None:
    """A save_pretrained folder of a CLIP text tower: its config (a CLIP one, no custom code), a tokenizer, and
    (unless random) safetensors weights. Refused in one line naming the file and the key."""
    config = read_json_object(folder / "config.json", EncoderNameError)
    for name in ("config.json", "tokenizer_config.json"):
        data = config if name == "config.json" else (
            read_json_object(folder / name, EncoderNameError) if (folder / name).is_file() else {})
        if "auto_map" in data:
            raise EncoderNameError(f"{folder / name}: auto_map asks to run the folder's own Python code; refused "
                                   f"(a CLIP text encoder needs none)")
    if config.get("model_type") not in TEXT_CONFIG_TYPES:
        raise EncoderNameError(f"{folder / 'config.json'}: model_type {config.get('model_type')!r}, expected one of "
                               f"{TEXT_CONFIG_TYPES}")
    if not any(all((folder / f).is_file() for f in files) for files in TOKENIZER_FILES):
        raise EncoderNameError(f"{folder}: no tokenizer ({' or '.join(' + '.join(f) for f in TOKENIZER_FILES)})")
    if not random and not (folder / TEXT_WEIGHTS).is_file():
        raise EncoderNameError(f"{folder}: no {TEXT_WEIGHTS} (weights are read from safetensors only)")


def check_text_name(name: str, random: bool) -> bool:
    """True for a local folder (checked: `check_text_folder`), False for a plain `owner/name` hub id."""
    if isinstance(name, str) and Path(name).is_dir():
        check_text_folder(Path(name), random)
        return True
    if not isinstance(name, str) or not HUB_ID.fullmatch(name) or ".." in name:
        raise EncoderNameError(f"text encoder {name!r}: neither an existing save_pretrained folder nor a plain "
                               f"owner/name hub id (e.g. {TEXT_ENCODER_DEFAULT})")
    return False


def _tokenizer(name: str):
    from transformers import CLIPTokenizer

    try:
        return CLIPTokenizer.from_pretrained(name, trust_remote_code=False)
    except OSError:
        raise
    except Exception as e:  # the tokenizers library's errors for a file that holds no tokenizer
        raise EncoderNameError(f"{name}: no loadable CLIP tokenizer ({type(e).__name__}: {str(e)[:200]})") from None


def _text_config(name: str, local: bool):
    """The CLIP text config, its sizes checked: on the meta device, the model's parameters may not exceed
    what the folder's weights file can hold (or RANDOM_MAX_BYTES without one)."""
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    where = Path(name) / "config.json" if local else name
    try:
        config = CLIPTextConfig.from_pretrained(name, trust_remote_code=False)
        with torch.device("meta"):
            nbytes = sum(p.numel() * 4 for p in CLIPTextModelWithProjection(config).parameters())
    except OSError:
        raise
    except Exception as e:  # transformers' and huggingface_hub's errors for values that build no CLIP tower
        raise EncoderNameError(f"{where}: not a CLIP text configuration ({type(e).__name__}: {e})") from None
    weights = Path(name) / TEXT_WEIGHTS
    limit = (WEIGHTS_FILE_FACTOR * weights.stat().st_size + WEIGHTS_SLACK_BYTES if local and weights.is_file()
             else RANDOM_MAX_BYTES)
    if nbytes > limit:
        raise EncoderNameError(f"{where}: declares a model of {nbytes / 1e6:.0f} MB of parameters, more than its "
                               f"weights can hold ({limit / 1e6:.0f} MB); refused before allocating it")
    return config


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
    from transformers import CLIPTextModelWithProjection
    from transformers.utils import logging

    logging.disable_progress_bar()  # one bar per 37-tensor load is noise in a cache log
    device = resolve_device(device) if isinstance(device, str) else device
    local = check_text_name(name, random)
    name = str(Path(name).resolve()) if local else name
    try:
        tokenizer = _tokenizer(name)
        config = _text_config(name, local)
        if random:
            with _seeded(RANDOM_SEED):
                model = CLIPTextModelWithProjection(config)
        else:
            model = CLIPTextModelWithProjection.from_pretrained(name, config=config, trust_remote_code=False,
                                                                use_safetensors=True if local else None)
    except OSError as e:
        raise EncoderWeightsNotFound(
            f"cannot load the CLIP text encoder {name!r} ({e}). Provide it: a directory written by "
            f"save_pretrained (model + tokenizer), or run once on a connected machine so the Hugging Face cache "
            f"holds {TEXT_ENCODER_DEFAULT}. Random weights still need a local config and tokenizer."
        ) from e
    identity = {"name": name, "source": "random" if random else ("dir" if local else "hub"),
                "checksum": weights_checksum(model), "dim": int(model.config.projection_dim)}
    return TextEncoder(model, tokenizer, identity, device)


def check_identity(identity, where: str = "the recorded encoders") -> None:
    """The encoders a cache or checkpoint records (`{"image": ..., "text": ...}`), their types and sources,
    before any name in it is used; refused in one line naming the key."""
    def need(ok: bool, key: str, value) -> None:
        if not ok:
            raise EncoderNameError(f"{where}: {key} {value!r} is not valid")

    need(isinstance(identity, dict), "encoders", type(identity).__name__)
    for part, sources in (("image", IMAGE_SOURCES), ("text", TEXT_SOURCES)):
        entry = identity.get(part)
        need(isinstance(entry, dict), part, entry)
        need(isinstance(entry.get("name"), str), f"{part}.name", entry.get("name"))
        need(entry.get("source") in sources, f"{part}.source", entry.get("source"))
        need(isinstance(entry.get("checksum"), str) and entry["checksum"].startswith("sha256:"),
             f"{part}.checksum", entry.get("checksum"))
    file = identity["image"].get("file")
    need(file is None or isinstance(file, str), "image.file", file)
    need(identity.get("compute_dtype", "auto") in COMPUTE_DTYPES, "compute_dtype", identity.get("compute_dtype"))


def load_encoders(identity: dict, device: str | torch.device = "cpu", dtype: str | torch.dtype = "auto",
                  image_weights: Path | None = None, text_encoder: str | None = None,
                  ) -> tuple[ImageEncoder, TextEncoder]:
    """Rebuild the encoders a cache/checkpoint names (`{"image": ..., "text": ...}`) and verify their weights.
    `image_weights` / `text_encoder` stand in for the recorded weights file / text encoder when those have moved
    (another machine); the recorded checksums still decide."""
    check_identity(identity)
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
