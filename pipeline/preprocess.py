"""The one preprocessing function (stage one AND stage three) and the RGB target. docs/DESIGN.md, "Preprocessing",
"RGB target"."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from cache_schemas import v1

IMAGE_SIZE = 224
PATCH_SIZE = 16
GRID = IMAGE_SIZE // PATCH_SIZE  # 14 patches per side
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
TARGET_GRID = 8
# Evenly spaced 8x8 sub-grid of the 14x14 patches: rows/cols 0, 2, 4, 6, 7, 9, 11, 13.
TARGET_ROWS = v1.evenly_spaced(0, GRID - 1, TARGET_GRID)
TARGET_PATCH_INDICES = tuple(r * GRID + c for r in TARGET_ROWS for c in TARGET_ROWS)
TARGET_PATCH_DIM = PATCH_SIZE * PATCH_SIZE * 3  # 768
TARGET_NORM_EPS = 1e-6

_MEAN = np.asarray(CLIP_MEAN, np.float32)
_STD = np.asarray(CLIP_STD, np.float32)


def upright(frames: np.ndarray, convention: str) -> np.ndarray:
    """(N, H, W, 3) frames as stored -> upright. robosuite's 'opengl' renders are upside down: rotate 180."""
    if convention == "opengl":
        return frames[:, ::-1, ::-1]
    if convention == "opencv":
        return frames
    raise ValueError(f"unknown image convention {convention!r} (expected 'opengl' or 'opencv')")


def preprocess_frames(frames: np.ndarray, convention: str) -> torch.Tensor:
    """(N, H, W, 3) uint8 raw frames -> (N, 3, 224, 224) float32, upright, bicubic-resized, CLIP-normalized."""
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"expected (N, H, W, 3) uint8 frames, got {frames.shape} {frames.dtype}")
    frames = upright(frames, convention)
    out = np.empty((len(frames), IMAGE_SIZE, IMAGE_SIZE, 3), np.float32)
    for i, frame in enumerate(frames):
        resized = cv2.resize(np.ascontiguousarray(frame), (IMAGE_SIZE, IMAGE_SIZE), interpolation=cv2.INTER_CUBIC)
        np.multiply(resized, np.float32(1 / 255), out=out[i])
    out -= _MEAN
    out /= _STD
    return torch.from_numpy(out).permute(0, 3, 1, 2)


def patchify(images: torch.Tensor) -> torch.Tensor:
    """(N, 3, 224, 224) -> (N, 196, 768), MAE-style: raster order, each patch flattened (row, col, channel)."""
    n = images.shape[0]
    x = images.reshape(n, 3, GRID, PATCH_SIZE, GRID, PATCH_SIZE)  # (n, c, h, p, w, q)
    return torch.einsum("nchpwq->nhwpqc", x).reshape(n, GRID * GRID, TARGET_PATCH_DIM)


def normalize_patches(x: torch.Tensor) -> torch.Tensor:
    """Each patch by its own mean and unbiased variance (MAE's norm_pix_loss)."""
    mean = x.mean(dim=-1, keepdim=True)
    var = x.var(dim=-1, keepdim=True, unbiased=True)
    return (x - mean) / torch.sqrt(var + TARGET_NORM_EPS)


def rgb_targets(images: torch.Tensor) -> torch.Tensor:
    """(N, 3, 224, 224) normalized images -> (N, 64, 768): the kept 8x8 grid of normalized patches."""
    return normalize_patches(patchify(images)[:, list(TARGET_PATCH_INDICES)])


def preprocessing_constants() -> dict:
    """What the manifest records so a reader can tell how the cache was made."""
    return {
        "upright": "rotate 180 degrees (img[::-1, ::-1]) when macros_image_convention == 'opengl'",
        "image_size": IMAGE_SIZE, "resize": "cv2.resize INTER_CUBIC on uint8", "scale": "1/255",
        "mean": list(CLIP_MEAN), "std": list(CLIP_STD), "patch_size": PATCH_SIZE,
        "rgb_target": {"patchify": "einsum chpwq->hwpqc", "grid": TARGET_GRID, "rows": list(TARGET_ROWS),
                       "patch_indices": list(TARGET_PATCH_INDICES), "patch_dim": TARGET_PATCH_DIM,
                       "norm": "per patch (x - mean) / sqrt(var_unbiased + 1e-6)", "eps": TARGET_NORM_EPS},
    }
