"""Writes one cache shard: the frames of a run of episodes, encoded and stored as a self-contained Zarr group.

The shard is built under a temporary name; each array is written in whole Zarr shard files (never appended
row by row), every chunk carries a crc32c, and only a fully written shard gets `complete: true` plus the list of
its data files, then is renamed into place. A crash therefore never leaves a shard that reads as valid.

Reading + preprocessing run in threads ahead of the encoder, writes run behind it, and encoder batches span
episode boundaries. Batches are formed from the shard's own frames only, so a shard's bytes do not depend on
which worker wrote it or on what was written before (a resumed build equals an uninterrupted one)."""

from __future__ import annotations

import os
import shutil
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from cache_schemas import v1
from cache_schemas.validate import data_files
from pipeline.encoders import ImageEncoder
from pipeline.libero_hdf5 import LiberoFile
from pipeline.plan import EpisodePlan
from pipeline.preprocess import preprocess_frames, rgb_targets

LOW_DIM = {"state/ee": "ee_states", "state/gripper": "gripper_states", "state/joint": "joint_states",
           "action": "actions"}


def shard_is_complete(path: Path) -> bool:
    import zarr

    try:
        return path.is_dir() and zarr.open_group(path, mode="r").attrs.get("complete") is True
    except Exception:
        return False


def _segments(episodes: list[EpisodePlan], files: dict[Path, LiberoFile], batch_size: int, low_dim: dict):
    """Yields encoder batches as lists of (convention, primary uint8, wrist uint8) pieces, across episodes.
    Low-dimensional arrays are collected into `low_dim` on the way."""
    batch, size = [], 0
    for ep in episodes:
        f = files[ep.source]
        demo = f.load(ep.demo_key)
        if ep.keep is not None:
            demo = demo.select(ep.keep)
        if len(demo) != ep.length:
            raise ValueError(f"{f.path}: data/{ep.demo_key}: {len(demo)} steps, planned {ep.length}")
        for name, key in LOW_DIM.items():
            low_dim[name].append(getattr(demo, key))
        start = 0
        while start < len(demo):
            take = min(batch_size - size, len(demo) - start)
            sl = slice(start, start + take)
            batch.append((f.image_convention, demo.agentview_rgb[sl], demo.eye_in_hand_rgb[sl]))
            size, start = size + take, start + take
            if size == batch_size:
                yield batch
                batch, size = [], 0
    if batch:
        yield batch


def _prepare(batch) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Pieces -> encoder input (2b images: primary then wrist) and both cameras' RGB targets (fp16)."""
    primary = torch.cat([preprocess_frames(p, conv) for conv, p, _ in batch])
    wrist = torch.cat([preprocess_frames(w, conv) for conv, _, w in batch])
    targets = [rgb_targets(x).to(torch.float16).numpy() for x in (primary, wrist)]
    return torch.cat([primary, wrist]), targets[0], targets[1]


def _prefetch(fn: Callable, items: Iterator, pool: ThreadPoolExecutor, depth: int) -> Iterator:
    pending: deque = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) >= depth:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def write_shard(root: Path, shard: int, episodes: list[EpisodePlan], files: dict[Path, LiberoFile],
                encoder: ImageEncoder, batch_size: int, dims: dict, on_frames: Callable[[int], None] = lambda n: None,
                prep_threads: int = 2) -> None:
    import zarr

    shards_dir = Path(root) / v1.SHARDS
    final = shards_dir / v1.shard_name(shard)
    for stale in shards_dir.glob(f".{final.name}.tmp-*"):  # left by a killed run; shards are never shared
        shutil.rmtree(stale, ignore_errors=True)
    tmp = shards_dir / f".{final.name}.tmp-{os.getpid()}"
    num_frames = sum(ep.length for ep in episodes)
    group = zarr.open_group(tmp, mode="w")
    arrays = {s.name: group.create_array(s.name, **v1.array_layout(s, num_frames, dims)) for s in v1.FRAME_ARRAYS}

    block = v1.FRAMES_PER_FILE
    buffers = {name: [] for name in ("image_tokens/primary", "image_tokens/wrist",
                                     "rgb_target/primary", "rgb_target/wrist")}
    low_dim = {name: [] for name in LOW_DIM}
    written, buffered = 0, 0
    def write_block(start: int, count: int, chunk: dict[str, np.ndarray]) -> None:
        for name, x in chunk.items():
            arrays[name][start:start + count] = x[:count]

    with ThreadPoolExecutor(prep_threads) as prep_pool, ThreadPoolExecutor(1) as write_pool:
        last_write = None

        def flush(upto: int):
            nonlocal written, buffered, last_write
            chunk = {n: np.concatenate(b) for n, b in buffers.items()}
            for n in buffers:
                buffers[n] = [chunk[n][upto:]]
            if last_write is not None:
                last_write.result()
            last_write = write_pool.submit(write_block, written, upto, chunk)
            written, buffered = written + upto, buffered - upto

        batches = _segments(episodes, files, batch_size, low_dim)
        for images, target_p, target_w in _prefetch(_prepare, batches, prep_pool, depth=prep_threads + 1):
            tokens = encoder.encode(images).to(torch.float16).cpu().numpy()
            b = len(target_p)
            for name, x in (("image_tokens/primary", tokens[:b]), ("image_tokens/wrist", tokens[b:]),
                            ("rgb_target/primary", target_p), ("rgb_target/wrist", target_w)):
                buffers[name].append(x)
            buffered += b
            on_frames(b)
            while buffered >= block:  # only whole Zarr shard files are written
                flush(block)
        if buffered:
            flush(buffered)
        last_write.result()
    for name, parts in low_dim.items():
        arrays[name][:] = np.concatenate(parts).astype(np.float32)
    group.attrs.update({"num_frames": num_frames, "episodes": [ep.episode_index for ep in episodes]})
    group.attrs.update({"files": data_files(tmp), "complete": True})  # last: the shard's commit record
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
