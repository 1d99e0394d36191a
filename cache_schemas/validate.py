"""Validation of a cache: the manifest, the tables, and every shard.

Zarr reads absent chunks as fill values, so a shard counts as complete only when its `complete` attribute is set
and every data file it recorded at completion is present with its recorded size. `deep=True` also reads every
chunk, which verifies each chunk's crc32c."""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
from pathlib import Path

import numpy as np

from cache_schemas import v1, v2
from common.errors import UserError
from common.files import read_json_object


class CacheError(UserError, RuntimeError):
    """A cache this code does not understand, or one that is incomplete or damaged."""


def data_files(shard_dir: Path) -> dict[str, int]:
    """Relative path -> size of every chunk file under a shard (Zarr metadata files excluded)."""
    out = {}
    for root, _, files in os.walk(shard_dir):
        for f in files:
            if f != "zarr.json":
                p = Path(root, f)
                out[p.relative_to(shard_dir).as_posix()] = p.stat().st_size
    return dict(sorted(out.items()))


def is_build_record(data) -> bool:
    """Whether `data` (a parsed build.json) is this project's build record: its marker where it has one, and
    every key a record has had since version 1, of the right type (older records carry no marker)."""
    if not isinstance(data, dict) or data.get("schema", v1.BUILD_SCHEMA) != v1.BUILD_SCHEMA:
        return False
    return all(isinstance(data.get(k), kind) for k, kind in v1.BUILD_KEYS.items())


def read_manifest(path: Path) -> dict:
    """A manifest.json's contents; one that is no JSON object (or far too large for one) is refused naming the file."""
    return read_json_object(path, CacheError)


def check_manifest(manifest: dict, where: Path) -> None:
    if manifest.get("schema") != v1.SCHEMA_NAME:
        raise CacheError(f"{where}: not a WorldDiT cache (schema {manifest.get('schema')!r})")
    version = manifest.get("schema_version")
    if version != v2.SCHEMA_VERSION:
        raise CacheError(f"{where}: cache schema version {version}, this code reads version {v2.SCHEMA_VERSION}; "
                         f"rebuild the cache with this version's `worlddit cache` (a new --out, or --overwrite), "
                         f"or use a matching release")
    missing = [k for k in v1.MANIFEST_KEYS if k not in manifest]
    if missing:
        raise CacheError(f"{where}: manifest lacks {missing}")
    for key, kind in MANIFEST_TYPES.items():
        value = _at(manifest, key)
        if not _is(value, kind):
            raise CacheError(f"{where}: {key} is {value!r}, expected {_describe(kind)}")
    if manifest["build"].get("token_dtype") not in v2.TOKEN_DTYPES:
        raise CacheError(f"{where}: build.token_dtype {manifest['build'].get('token_dtype')!r}, expected one of "
                         f"{v2.TOKEN_DTYPES}")
    for name, dims in STAT_DIMS.items():
        for part in ("mean", "std"):
            value = _at(manifest, f"stats.{name}.{part}")
            if not (isinstance(value, list) and len(value) == dims and all(_is(x, float) for x in value)):
                raise CacheError(f"{where}: stats.{name}.{part} is {str(value)[:80]}, expected {dims} finite numbers")


# Widths and counts a manifest may declare: far above any real encoder, low enough that a forged one cannot make
# a reader allocate more than a frame of a real cache (ViT-L/14 at 336 has 577 tokens of 1024).
MAX_WIDTH, MAX_TOKENS, MAX_PATCHES = 1 << 14, 1 << 12, 1 << 10
_SIZE = (int, 1, MAX_WIDTH)
_COUNT = (int, 0, 1 << 40)
# dotted key -> type, or (int, lo, hi), or a list type [element kind]
MANIFEST_TYPES = {
    "suite": str, "encoders": dict, "encoders.image": dict, "encoders.text": dict,
    "encoders.image.name": str, "encoders.image.source": str, "encoders.image.checksum": str,
    "encoders.image.token_dim": _SIZE, "encoders.image.num_tokens": (int, 2, MAX_TOKENS),
    "encoders.text.name": str, "encoders.text.source": str, "encoders.text.checksum": str, "encoders.text.dim": _SIZE,
    "preprocessing": dict, "preprocessing.scale": str, "preprocessing.mean": [float], "preprocessing.std": [float],
    "preprocessing.rgb_target": dict, "preprocessing.rgb_target.patch_indices": [(int, 0, MAX_PATCHES)],
    "preprocessing.rgb_target.rows": [(int, 0, MAX_PATCHES)], "preprocessing.rgb_target.patch_dim": _SIZE,
    "preprocessing.rgb_target.eps": float, "windows": dict, "windows.context_steps": (int, 1, 64),
    "windows.horizon": (int, 1, 64), "sources": list, "counts": dict, "stats": dict, "build": dict,
    **{f"counts.{k}": _COUNT for k in ("tasks", "episodes", "frames", "windows", "shards", "train_episodes",
                                       "val_episodes", "train_windows", "val_windows")},
}
STAT_DIMS = {"action": 7, "state_ee": 6, "state_gripper": 2, "state_joint": 7}


def _at(data, dotted: str):
    for key in dotted.split("."):
        data = data.get(key) if isinstance(data, dict) else None
    return data


def _is(value, kind) -> bool:
    if isinstance(kind, list):
        return isinstance(value, list) and 0 < len(value) <= MAX_PATCHES and all(_is(x, kind[0]) for x in value)
    if isinstance(kind, tuple):
        return _is(value, kind[0]) and kind[1] <= value <= kind[2]
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


def _describe(kind) -> str:
    if isinstance(kind, list):
        return f"a list of {_describe(kind[0])}"
    if isinstance(kind, tuple):
        return f"an integer in [{kind[1]}, {kind[2]}]"
    return {float: "a finite number", int: "an integer", str: "a string", dict: "an object",
            list: "a list"}[kind]


def check_table(columns: dict[str, np.ndarray], spec: dict[str, str], where: str) -> None:
    missing = [c for c in spec if c not in columns]
    if missing:
        raise CacheError(f"{where}: missing columns {missing}")
    for name, kind in spec.items():
        ok = columns[name].dtype.kind in ("U", "O") if kind == "string" else columns[name].dtype == np.dtype(kind)
        if not ok:
            raise CacheError(f"{where}: column {name!r} has dtype {columns[name].dtype}, expected {kind}")


def check_tables(episodes: dict, windows: dict, tasks: dict, manifest: dict, root: Path) -> None:
    """The tables' values against each other and the manifest (their columns and dtypes: `check_table`): one
    row per episode, frames and shards where the counts say, every window of a listed episode."""
    counts = manifest["counts"]

    def need(ok, table: str, what: str) -> None:
        if not ok:
            raise CacheError(f"{root / table}: {what}")

    n_tasks, ep = len(tasks["task_index"]), episodes["episode_index"]
    need(sorted(tasks["task_index"].tolist()) == list(range(n_tasks)), v1.TASKS, "task_index is not 0 .. N-1")
    need(len(ep) == counts["episodes"], v1.EPISODES, f"{len(ep)} rows, the manifest counts {counts['episodes']}")
    need(len(np.unique(ep)) == len(ep), v1.EPISODES, "an episode_index is listed twice")
    need(((episodes["length"] > 0) & (episodes["offset"] >= 0)).all(), v1.EPISODES, "a length < 1 or offset < 0")
    need(((episodes["shard"] >= 0) & (episodes["shard"] < counts["shards"])).all(), v1.EPISODES,
         f"a shard outside [0, {counts['shards']})")
    need(((episodes["task_index"] >= 0) & (episodes["task_index"] < n_tasks)).all(), v1.EPISODES,
         f"a task_index outside [0, {n_tasks})")
    need(int(episodes["length"].sum()) == counts["frames"], v1.EPISODES,
         f"lengths sum to {int(episodes['length'].sum())} frames, the manifest counts {counts['frames']}")
    for table, rows in ((v1.EPISODES, episodes), (v1.WINDOWS, windows)):
        need(set(np.unique(rows["split"]).tolist()) <= set(v1.SPLITS), table, f"a split other than {v1.SPLITS}")
    need(np.isin(windows["episode_index"], ep).all(), v1.WINDOWS, "a window of an episode the episodes table lacks")


@contextlib.contextmanager
def _quiet_asyncio():
    """zarr reads a block's chunks as concurrent tasks; when one fails its crc32c, the others are dropped and
    asyncio logs each as 'Task was destroyed but it is pending': noise after the one problem that matters."""
    logger = logging.getLogger("asyncio")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    except Exception:
        gc.collect()  # the dropped tasks are collected (and would log) here, still inside the quiet block
        raise
    finally:
        logger.setLevel(level)


def check_shard(group, shard_dir: Path, num_frames: int, specs, dims: dict, deep: bool = False) -> list[str]:
    """Problems found in one shard, whose frame arrays should be `specs` (an empty list means valid)."""
    attrs = dict(group.attrs)
    if attrs.get("complete") is not True:
        return [f"{shard_dir.name}: not marked complete"]
    if not isinstance(attrs.get("files"), dict):
        return [f"{shard_dir.name}: no record of its data files"]
    problems = []
    if attrs.get("num_frames") != num_frames:
        problems.append(f"{shard_dir.name}: {attrs.get('num_frames')} frames, episodes table says {num_frames}")
    for spec in specs:
        want = v1.concrete_shape(spec, {**dims, "F": num_frames})
        try:
            arr = group[spec.name]
        except KeyError:
            problems.append(f"{shard_dir.name}/{spec.name}: missing array")
            continue
        if tuple(arr.shape) != want or np.dtype(arr.dtype) != np.dtype(spec.dtype):
            problems.append(f"{shard_dir.name}/{spec.name}: {arr.shape} {arr.dtype}, expected {want} {spec.dtype}")
            continue
        # every frame lies in a recorded data file, so the frame count is backed by bytes on disk
        per_file = (arr.shards or (0,))[0]
        needed = [f"{spec.name}/c/{n}" + "/0" * (len(want) - 1) for n in range(-(-num_frames // max(1, per_file)))]
        unrecorded = [f for f in needed if f not in attrs["files"]]
        if per_file < 1 or unrecorded:
            problems.append(f"{shard_dir.name}/{spec.name}: data file {unrecorded[:1] or '?'} not recorded at "
                            f"completion")
            continue
        if spec.codec is None:  # raw frames: each file holds its frames' bytes, so the count costs real bytes
            frame = v2.frame_nbytes(spec, dims) + 4
            short = [f for n, f in enumerate(needed) if not isinstance(attrs["files"][f], int)
                     or attrs["files"][f] < min(per_file, num_frames - n * per_file) * frame]
            if short:
                problems.append(f"{shard_dir.name}/{short[0]}: smaller than the frames it should hold")
                continue
        if deep:
            try:
                for start in range(0, num_frames, v1.FRAMES_PER_FILE):
                    with _quiet_asyncio():
                        block = arr[start:start + v1.FRAMES_PER_FILE]
                    if not np.isfinite(block).all():
                        problems.append(f"{shard_dir.name}/{spec.name}: non-finite values near frame {start}")
                        break
            except Exception as e:  # a crc32c mismatch surfaces here
                problems.append(f"{shard_dir.name}/{spec.name}: unreadable ({e})")
    recorded = attrs["files"]
    present = data_files(shard_dir)
    for path, size in recorded.items():
        if path not in present:
            problems.append(f"{shard_dir.name}/{path}: data file missing (would read back as zeros)")
        elif present[path] != size:
            problems.append(f"{shard_dir.name}/{path}: {present[path]} bytes, {size} recorded at completion")
    return problems
