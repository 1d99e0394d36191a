"""The parts of the cache contract that version 1 defined and version 2 kept: the directory layout, the tables,
the manifest's keys, shard naming and the symbolic dimensions. The frame arrays of the current version (names,
dtypes, codecs) are in cache_schemas/v2.py.

docs/DESIGN.md, "Cache format (version 2)". Symbolic dimensions: F frames in a shard, T image tokens (1 + 196),
D image token width, R kept RGB-target patches (64), Q patch size (768), E text embedding width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError

SCHEMA_NAME = "worlddit-cache"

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
    codec: str | None = None  # a compressor before the crc32c, or None: a chunk's bytes are its values


TEXT_ARRAY = ArraySpec("text_embeds", ("N", "E"), "float32")

# Frames per Zarr shard file (one write, one file). Inside it every frame is its own chunk with its own
# crc32c, so a reader fetches exactly the frames it needs and flipped bytes fail loudly.
FRAMES_PER_FILE = 256

EPISODE_COLUMNS = {"episode_index": "int64", "shard": "int64", "offset": "int64", "length": "int64",
                   "task_index": "int64", "source_file": "string", "demo_key": "string", "split": "string"}
# Written for every source; a cache without them (built from HDF5 before they existed) is read with the task
# name of each row's source_file. origin: where the episode came from, as JSON (pipeline.sources.Source.origin).
EPISODE_SOURCE_COLUMNS = {"task_name": "string", "origin": "string"}
WINDOW_COLUMNS = {"window_index": "int64", "episode_index": "int64", "start": "int64", "split": "string"}
TASK_COLUMNS = {"task_index": "int64", "instruction": "string"}
SPLITS = ("train", "val")

# build.json's marker (`schema`) and the keys every build record has had since version 1 (its value types): a
# folder is a cache, whose own entries a rebuild may remove, only when its build.json is such a record. Records
# written before the marker existed are recognized by these keys alone.
BUILD_SCHEMA = "worlddit-cache-build"
BUILD_KEYS = {"suite": str, "encoders": dict, "preprocessing": dict, "windows": dict, "sources": list,
              "options": dict}
# Keys every manifest has (since version 1); stage two relies on them.
MANIFEST_KEYS = ("schema", "schema_version", "suite", "encoders", "preprocessing", "windows", "sources",
                 "counts", "stats", "build")


def evenly_spaced(first: int, last: int, n: int) -> tuple[int, ...]:
    """n patch rows (= cols) spread evenly over first..last, both ends kept: docs/DESIGN.md, "RGB target"."""
    return tuple(int(r) for r in np.round(np.linspace(first, last, n)))


def target_subgrid(rgb_target: dict, per_camera: int) -> list[int]:
    """Positions, among a cache's RGB-target patches of one camera (its manifest's preprocessing.rgb_target),
    of the evenly spaced sub-grid of `per_camera` patches that a network with fewer RGB tokens predicts
    (`worlddit train --rgb-patches 16`: 16 of the 64). All of them when per_camera is the cache's count."""
    rows, side = list(rgb_target["rows"]), math.isqrt(per_camera)
    if side * side != per_camera or not 1 < side <= len(rows):
        raise ConfigError(f"{per_camera} RGB patches per camera: need a square number between 4 and "
                          f"{len(rows) ** 2} (the cache keeps a {len(rows)}x{len(rows)} grid)")
    sub = evenly_spaced(rows[0], rows[-1], side)
    if not set(sub) <= set(rows):
        raise ConfigError(f"a {side}x{side} RGB grid (rows {sub}) is not part of the cache's (rows {rows})")
    at = [rows.index(r) for r in sub]
    return [i * len(rows) + j for i in at for j in at]


def task_name(source_file: str) -> str:
    """The LIBERO task name of a raw task file `<TASK_NAME>_demo.hdf5` (an episodes row's `source_file`)."""
    return Path(source_file).name.removesuffix(".hdf5").removesuffix("_demo")


def episode_task_names(episodes: dict) -> list[str]:
    """The LIBERO task name of each row of an episodes table: its `task_name` column (LeRobot sources name
    their data files by chunk, not by task), else the task name of its HDF5 `source_file`."""
    if "task_name" in episodes:
        return [str(name) for name in episodes["task_name"]]
    return [task_name(str(f)) for f in episodes["source_file"]]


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
