"""Validation of a cache: the manifest, the tables, and every shard.

Zarr reads absent chunks as fill values, so a shard counts as complete only when its `complete` attribute is set
and every data file it recorded at completion is present with its recorded size. `deep=True` also reads every
chunk, which verifies each chunk's crc32c."""

from __future__ import annotations

import contextlib
import gc
import logging
import os
from pathlib import Path

import numpy as np

from cache_schemas import v1, v2
from common.errors import UserError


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
    if manifest["build"].get("token_dtype") not in v2.TOKEN_DTYPES:
        raise CacheError(f"{where}: build.token_dtype {manifest['build'].get('token_dtype')!r}, expected one of "
                         f"{v2.TOKEN_DTYPES}")


def check_table(columns: dict[str, np.ndarray], spec: dict[str, str], where: str) -> None:
    missing = [c for c in spec if c not in columns]
    if missing:
        raise CacheError(f"{where}: missing columns {missing}")
    for name, kind in spec.items():
        ok = columns[name].dtype.kind in ("U", "O") if kind == "string" else columns[name].dtype == np.dtype(kind)
        if not ok:
            raise CacheError(f"{where}: column {name!r} has dtype {columns[name].dtype}, expected {kind}")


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
    recorded = attrs.get("files", {})
    present = data_files(shard_dir)
    for path, size in recorded.items():
        if path not in present:
            problems.append(f"{shard_dir.name}/{path}: data file missing (would read back as zeros)")
        elif present[path] != size:
            problems.append(f"{shard_dir.name}/{path}: {present[path]} bytes, {size} recorded at completion")
    return problems
