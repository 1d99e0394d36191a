"""Cache format version 1, as code: the one place both stages read names, shapes, dtypes and codecs from.

DESIGN.md, "Cache format (version 1)". Symbolic dimensions: F frames in a shard, T image tokens (1 + 196),
D image token width, R kept RGB-target patches (64), Q patch size (768), E text embedding width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA_NAME = "worlddit-cache"
SCHEMA_VERSION = 1

MANIFEST = "manifest.json"
BUILD_CONFIG = "build.json"  # written first: what a re-run must agree with
EPISODES = "episodes.parquet"
WINDOWS = "windows.parquet"
TASKS = "tasks.parquet"
TEXT = "text.zarr"
SHARDS = "shards"
CAMERAS = ("primary", "wrist")  # agentview, eye-in-hand


@dataclass(frozen=True)
class ArraySpec:
    name: str
    shape: tuple  # ints or symbol names
    dtype: str


FRAME_ARRAYS = (
    ArraySpec("image_tokens/primary", ("F", "T", "D"), "float16"),
    ArraySpec("image_tokens/wrist", ("F", "T", "D"), "float16"),
    ArraySpec("rgb_target/primary", ("F", "R", "Q"), "float16"),
    ArraySpec("rgb_target/wrist", ("F", "R", "Q"), "float16"),
    ArraySpec("state/ee", ("F", 6), "float32"),
    ArraySpec("state/gripper", ("F", 2), "float32"),
    ArraySpec("state/joint", ("F", 7), "float32"),
    ArraySpec("action", ("F", 7), "float32"),
)
FRAME_ARRAY_NAMES = tuple(a.name for a in FRAME_ARRAYS)
TEXT_ARRAY = ArraySpec("text_embeds", ("N", "E"), "float32")

# Frames per Zarr shard file (one write, one file). Inside it every frame is its own chunk with its own
# crc32c, so a reader fetches exactly the frames it needs and flipped bytes fail loudly.
FRAMES_PER_FILE = 256

EPISODE_COLUMNS = {"episode_index": "int64", "shard": "int64", "offset": "int64", "length": "int64",
                   "task_index": "int64", "source_file": "string", "demo_key": "string", "split": "string"}
WINDOW_COLUMNS = {"window_index": "int64", "episode_index": "int64", "start": "int64", "split": "string"}
TASK_COLUMNS = {"task_index": "int64", "instruction": "string"}
SPLITS = ("train", "val")

# Keys every version-1 manifest has; stage two relies on them.
MANIFEST_KEYS = ("schema", "schema_version", "suite", "encoders", "preprocessing", "windows", "sources",
                 "counts", "stats", "build")


def evenly_spaced(first: int, last: int, n: int) -> tuple[int, ...]:
    """n patch rows (= cols) spread evenly over first..last, both ends kept: DESIGN.md, "RGB target"."""
    return tuple(int(r) for r in np.round(np.linspace(first, last, n)))


def target_subgrid(rgb_target: dict, per_camera: int) -> list[int]:
    """Positions, among a cache's RGB-target patches of one camera (its manifest's preprocessing.rgb_target),
    of the evenly spaced sub-grid of `per_camera` patches that a network with fewer RGB tokens predicts
    (`worlddit train --rgb-patches 16`: 16 of the 64). All of them when per_camera is the cache's count."""
    rows, side = list(rgb_target["rows"]), math.isqrt(per_camera)
    if side * side != per_camera or not 1 < side <= len(rows):
        raise ValueError(f"{per_camera} RGB patches per camera: need a square number between 4 and "
                         f"{len(rows) ** 2} (the cache keeps a {len(rows)}x{len(rows)} grid)")
    sub = evenly_spaced(rows[0], rows[-1], side)
    if not set(sub) <= set(rows):
        raise ValueError(f"a {side}x{side} RGB grid (rows {sub}) is not part of the cache's (rows {rows})")
    at = [rows.index(r) for r in sub]
    return [i * len(rows) + j for i in at for j in at]


def task_name(source_file: str) -> str:
    """The LIBERO task name of a raw task file `<TASK_NAME>_demo.hdf5` (an episodes row's `source_file`)."""
    return Path(source_file).name.removesuffix(".hdf5").removesuffix("_demo")


def shard_name(shard: int) -> str:
    return f"{shard:05d}.zarr"


def dims_from_manifest(manifest: dict) -> dict:
    """Values of the symbolic dimensions (except F and N) for a cache."""
    image, text = manifest["encoders"]["image"], manifest["encoders"]["text"]
    target = manifest["preprocessing"]["rgb_target"]
    return {"T": image["num_tokens"], "D": image["token_dim"], "R": len(target["patch_indices"]),
            "Q": target["patch_dim"], "E": text["dim"]}


def concrete_shape(spec: ArraySpec, dims: dict) -> tuple:
    return tuple(dims[d] if isinstance(d, str) else d for d in spec.shape)


def array_layout(spec: ArraySpec, num_frames: int, dims: dict) -> dict:
    """Keyword arguments for `zarr.create_array` (shape, dtype, chunking, codecs) of one frame array."""
    from zarr.codecs import Crc32cCodec

    per_frame = concrete_shape(spec, {**dims, "F": 1})
    frames_per_file = max(1, min(FRAMES_PER_FILE, num_frames))
    return {"shape": (num_frames, *per_frame[1:]), "dtype": spec.dtype, "chunks": per_frame,
            "shards": (frames_per_file, *per_frame[1:]), "compressors": [Crc32cCodec()], "fill_value": 0,
            "config": {"write_empty_chunks": True}}
