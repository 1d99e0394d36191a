"""Cache format version 2, as code: the frame arrays (names, shapes, dtypes, codecs) and how their stored values
become the values of the batch contract. The directory layout, tables and symbolic dimensions are version 1's
(cache_schemas/v1.py); this module is what changed, and the only place both stages read it from.

What a frame stores, and why:
- `rgb_target/<camera>` (F, R, Q) uint8: the kept 16x16 patches of the 224x224 bicubic resize of the uint8
  frame, exactly (that resize is uint8), flattened (row, col, channel) as docs/DESIGN.md's patchify. The per-patch
  normalization of docs/DESIGN.md ("RGB target") is applied when a batch is formed, on the training device
  (`normalize_targets`): no loss, half of float16's bytes, and zstd roughly halves them again (pixels compress).
- `image_tokens/<camera>` (F, T, D) float16, stored raw (float16 features barely compress, and raw chunks are
  read by the kernel straight into a batch); or, with `--token-dtype int8`, int8 plus
  `image_token_scales/<camera>` (F, D + T) float16, a scale per channel and one per token of each frame:
  x[t, d] ~ q[t, d] * channel[d] * token[t]. Real ViT features have a few channels far larger than the rest
  (a per-token absmax alone spends the 8 bits on them) and a few tokens with far larger norms (a per-channel
  absmax alone spends the bits on those), so `quantize_tokens` first takes out each token's scale, measured
  with every channel at equal weight (so the outlier channels do not decide it), then quantizes each channel
  by its absmax over the frame's tokens. bench/cache_format.py measures the alternatives.
- state and action arrays float32, as in version 1.
Every chunk (one frame of one array) carries a crc32c of its stored bytes."""

from __future__ import annotations

import numpy as np
import torch

from cache_schemas import v1
from cache_schemas.v1 import ArraySpec, concrete_shape

SCHEMA_VERSION = 2
# Versions whose caches give a policy the same inputs (version 2 changed how RGB targets are stored, not their
# values): a checkpoint trained on any of them fits this code's caches.
POLICY_INPUT_VERSIONS = (1, 2)
TOKEN_DTYPES = ("float16", "int8")
TOKEN_DTYPE_DEFAULT = "float16"
TARGET_ZSTD_LEVEL = 3  # higher levels gain a few percent at several times the encoding cost
INT8_MAX = 127


def scales_name(tokens: str) -> str:
    """`image_tokens/primary` -> `image_token_scales/primary`: the int8 scales of a token array."""
    return tokens.replace("image_tokens/", "image_token_scales/")


def frame_arrays(token_dtype: str) -> tuple[ArraySpec, ...]:
    if token_dtype not in TOKEN_DTYPES:
        raise ValueError(f"token dtype {token_dtype!r}: choose from {TOKEN_DTYPES}")
    out = []
    for camera in v1.CAMERAS:
        out.append(ArraySpec(f"image_tokens/{camera}", ("F", "T", "D"), token_dtype))
        if token_dtype == "int8":
            out.append(ArraySpec(scales_name(f"image_tokens/{camera}"), ("F", "S"), "float16"))
    out += [ArraySpec(f"rgb_target/{camera}", ("F", "R", "Q"), "uint8", "zstd") for camera in v1.CAMERAS]
    out += [ArraySpec("state/ee", ("F", 6), "float32"), ArraySpec("state/gripper", ("F", 2), "float32"),
            ArraySpec("state/joint", ("F", 7), "float32"), ArraySpec("action", ("F", 7), "float32")]
    return tuple(out)


def token_dtype_of(manifest: dict) -> str:
    return manifest["build"]["token_dtype"]


def dims(base: dict) -> dict:
    """v1's symbolic dimensions (`v1.dims_from_manifest`) plus S = D + T, the scales of one int8 token frame."""
    return {**base, "S": base["D"] + base["T"]}


def frame_nbytes(spec: ArraySpec, dims: dict) -> int:
    """Bytes of one frame of an array before its codec (its stored size when it has none)."""
    return int(np.prod(concrete_shape(spec, {**dims, "F": 1}))) * np.dtype(spec.dtype).itemsize


def bytes_per_frame(token_dtype: str, dims: dict) -> int:
    """Frame bytes of every array before codecs: what a build's projected size multiplies (an upper bound,
    since only the RGB targets have a codec)."""
    return sum(frame_nbytes(s, dims) for s in frame_arrays(token_dtype))


def array_layout(spec: ArraySpec, num_frames: int, dims: dict) -> dict:
    """Keyword arguments for `zarr.create_array` (shape, dtype, chunking, codecs) of one frame array: one chunk
    per frame inside shard files of v1.FRAMES_PER_FILE frames."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    per_frame = concrete_shape(spec, {**dims, "F": 1})
    frames_per_file = max(1, min(v1.FRAMES_PER_FILE, num_frames))
    codec = [ZstdCodec(level=TARGET_ZSTD_LEVEL)] if spec.codec == "zstd" else []
    return {"shape": (num_frames, *per_frame[1:]), "dtype": spec.dtype, "chunks": per_frame,
            "shards": (frames_per_file, *per_frame[1:]), "compressors": [*codec, Crc32cCodec()], "fill_value": 0,
            "config": {"write_empty_chunks": True}}


# ---- stored values -> batch-contract values (any device; numpy callers go through torch.from_numpy) ---------
def normalize_targets(pixels: torch.Tensor, preprocessing: dict) -> torch.Tensor:
    """(..., Q) uint8 pixel patches -> float32 RGB targets: the image normalization (1/255, CLIP mean and std)
    then each patch by its own mean and unbiased variance, in that order and in float32 as stage one
    computed version 1's targets (`preprocessing` is the manifest's)."""
    mean = torch.tensor(preprocessing["mean"], dtype=torch.float32, device=pixels.device)
    std = torch.tensor(preprocessing["std"], dtype=torch.float32, device=pixels.device)
    if preprocessing["scale"] != "1/255":
        raise ValueError(f"pixel scale {preprocessing['scale']!r}: version 2 stores 8-bit pixels (scale 1/255)")
    x = pixels.to(torch.float32) * np.float32(1 / 255)
    x = ((x.unflatten(-1, (-1, len(mean))) - mean) / std).flatten(-2)
    patch_mean = x.mean(dim=-1, keepdim=True)
    var = x.var(dim=-1, keepdim=True, unbiased=True)
    return (x - patch_mean) / torch.sqrt(var + preprocessing["rgb_target"]["eps"])


def quantize_tokens(tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(F, T, D) float tokens -> (int8 (F, T, D), float16 scales (F, D + T): channel scales, then token scales).
    A token's scale is its RMS over channels each first divided by its RMS over the frame's tokens; the
    channel scales are the absmax over tokens of what remains, so every value fits the int8 range."""
    tiny = torch.finfo(torch.float16).tiny
    x = tokens.float()
    channel_rms = x.pow(2).mean(dim=1, keepdim=True).sqrt().clamp_min(tiny)  # (F, 1, D), only to weigh channels
    token = (x / channel_rms).pow(2).mean(dim=2).sqrt().clamp_min(tiny).half()  # (F, T)
    y = x / token.float()[:, :, None]
    channel = (y.abs().amax(dim=1) / INT8_MAX).clamp_min(tiny).half()  # (F, D)
    q = torch.round(y / channel.float()[:, None]).clamp_(-INT8_MAX, INT8_MAX).to(torch.int8)
    return q, torch.cat([channel, token], dim=1)


def dequantize_tokens(q: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """int8 (..., T, D) and their scales (..., D + T) -> float32 tokens."""
    d = q.shape[-1]
    channel, token = scales[..., :d].float(), scales[..., d:].float()
    return q.float() * token[..., :, None] * channel[..., None, :]
