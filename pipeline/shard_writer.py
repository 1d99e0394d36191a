"""Writes one cache shard: the frames of a run of episodes, encoded and stored as a self-contained Zarr group.

The shard is built under a temporary name; each array is written in whole Zarr shard files (never appended
row by row), every chunk carries a crc32c, and only a fully written shard gets `complete: true` plus the list of
its data files, then is renamed into place. A crash therefore never leaves a shard that reads as valid.

Reading + preprocessing run in threads ahead of the encoder, writes run behind it, and encoder batches span
episode boundaries. Batches are formed from the shard's own frames only, so a shard's bytes do not depend on
which worker wrote it or on what was written before (a resumed build equals an uninterrupted one).

A disk that fills (ENOSPC) ends the shard with `DiskFullError`: its temporary directory is removed (it could
never become valid, and its bytes are what the disk lacks), complete shards stay, and the same command
resumes once space is freed."""

from __future__ import annotations

import errno
import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from cache_schemas import v1, v2
from cache_schemas.validate import data_files
from common.errors import UserError
from common.files import UnsafePathError, is_temporary_name, make_exclusive_dir, temporary_name
from common.threads import ordered_map
from pipeline.encoders import ImageEncoder
from pipeline.plan import EpisodePlan
from pipeline.preprocess import CLIP_MEAN, CLIP_STD, TARGET_PATCH_INDICES, patchify, preprocess_frames
from pipeline.sources import Source

LOW_DIM = {"state/ee": "ee_states", "state/gripper": "gripper_states", "state/joint": "joint_states",
           "action": "actions"}


class DiskFullError(UserError, RuntimeError):
    """The cache's disk filled up during a build."""


@contextmanager
def full_disk_resumable(root: Path, what: str):
    """An ENOSPC inside ends in `DiskFullError` naming `what`: every write of a build is atomic (a shard under
    a temporary name, each file by rename), so what is complete stays and the same command resumes."""
    try:
        yield
    except OSError as e:
        if e.errno != errno.ENOSPC:
            raise
        raise DiskFullError(f"{root}: the disk is full ({what}); complete shards are kept: free space and run "
                            f"the same command again to resume") from None


def shard_is_complete(path: Path) -> bool:
    import zarr

    try:
        return path.is_dir() and zarr.open_group(path, mode="r").attrs.get("complete") is True
    except Exception:
        return False


def _segments(episodes: list[EpisodePlan], source: Source, batch_size: int, low_dim: dict):
    """Yields encoder batches as lists of (convention, primary uint8, wrist uint8) pieces, across episodes.
    Low-dimensional arrays are collected into `low_dim` on the way."""
    batch, size = [], 0
    for ep in episodes:
        demo, convention = source.load(ep.ref), source.image_convention(ep.ref)
        if ep.keep is not None:
            demo = demo.select(ep.keep)
        if len(demo) != ep.length:
            raise ValueError(f"{source.root}: {ep.ref.file} {ep.ref.key}: {len(demo)} steps, planned {ep.length}")
        for name, key in LOW_DIM.items():
            low_dim[name].append(getattr(demo, key))
        start = 0
        while start < len(demo):
            take = min(batch_size - size, len(demo) - start)
            sl = slice(start, start + take)
            batch.append((convention, demo.agentview_rgb[sl], demo.eye_in_hand_rgb[sl]))
            size, start = size + take, start + take
            if size == batch_size:
                yield batch
                batch, size = [], 0
    if batch:
        yield batch


def target_pixels(images: torch.Tensor) -> np.ndarray:
    """(N, 3, 224, 224) preprocessed images -> (N, 64, 768) uint8: the kept patches of the resized uint8 frame.
    The image normalization is undone and rounded, which recovers those bytes exactly (float32 keeps the error
    below 1e-4 of a level), so the one preprocessing function stays the only place that resizes."""
    patches = patchify(images)[:, list(TARGET_PATCH_INDICES)].unflatten(-1, (-1, 3))
    pixels = (patches * torch.tensor(CLIP_STD) + torch.tensor(CLIP_MEAN)) * 255
    return torch.round(pixels).clamp_(0, 255).to(torch.uint8).flatten(-2).numpy()


def _prepare(batch) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Pieces -> encoder input (2b images: primary then wrist) and both cameras' RGB-target pixels (uint8)."""
    primary = torch.cat([preprocess_frames(p, conv) for conv, p, _ in batch])
    wrist = torch.cat([preprocess_frames(w, conv) for conv, _, w in batch])
    return torch.cat([primary, wrist]), target_pixels(primary), target_pixels(wrist)


def _stored_tokens(tokens: torch.Tensor, token_dtype: str) -> dict[str, np.ndarray]:
    """Encoder output (2b, T, D), primary then wrist -> the token arrays (and int8 scales) of both cameras, as
    numpy; cast or quantized on the encoder's device, so less crosses to the host."""
    b = len(tokens) // 2
    out = {}
    for camera, x in zip(v1.CAMERAS, (tokens[:b], tokens[b:]), strict=True):
        name = f"image_tokens/{camera}"
        if token_dtype == "int8":
            q, scales = v2.quantize_tokens(x)
            out[name], out[v2.scales_name(name)] = q.cpu().numpy(), scales.cpu().numpy()
        else:
            out[name] = x.to(torch.float16).cpu().numpy()
    return out


def write_shard(root: Path, shard: int, episodes: list[EpisodePlan], source: Source,
                encoder: ImageEncoder, batch_size: int, dims: dict, on_frames: Callable[[int], None] = lambda n: None,
                prep_threads: int = 2) -> None:
    """Write shard `shard` in the format the build record (written first, read by every worker) names."""
    shards_dir = Path(root) / v1.SHARDS
    final = shards_dir / v1.shard_name(shard)
    if final.exists() or final.is_symlink():  # the build writes only shards that are not complete
        raise UnsafePathError(f"{final}: exists but is not a complete shard (a user's entry, a link, or a damaged "
                              f"shard at its name); refusing to replace it: move it away, or rebuild the damaged "
                              f"shards of a finished cache with --repair")
    for stale in shards_dir.iterdir():  # left by a killed run; shards are never shared
        if is_temporary_name(stale.name, final.name) and stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale)
    tmp = temporary_name(final)
    token_dtype = json.loads((Path(root) / v1.BUILD_CONFIG).read_text())["options"]["token_dtype"]
    make_exclusive_dir(tmp)
    try:
        with full_disk_resumable(root, f"writing shard {final.name}"):
            _write(tmp, episodes, source, encoder, batch_size, v2.dims(dims), token_dtype, on_frames, prep_threads)
    except DiskFullError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.rename(tmp, final)


class _BlockWriter:
    """Encoded frames buffered until a whole Zarr shard file (FRAMES_PER_FILE frames) can be written, each such
    write in a background thread while the next frames are encoded: only whole files are ever written."""

    def __init__(self, arrays: dict, names: list[str], pool: ThreadPoolExecutor):
        self.arrays, self.pool = arrays, pool
        self.buffers: dict[str, list[np.ndarray]] = {name: [] for name in names}
        self.written = self.buffered = 0
        self.pending = None  # the write in flight

    def add(self, parts: dict[str, np.ndarray]) -> None:
        for name, x in parts.items():
            self.buffers[name].append(x)
        self.buffered += len(next(iter(parts.values())))
        while self.buffered >= v1.FRAMES_PER_FILE:
            self._flush(v1.FRAMES_PER_FILE)

    def finish(self) -> None:
        if self.buffered:
            self._flush(self.buffered)
        if self.pending is not None:
            self.pending.result()

    def _flush(self, count: int) -> None:
        chunk = {name: np.concatenate(parts) for name, parts in self.buffers.items()}
        for name in self.buffers:
            self.buffers[name] = [chunk[name][count:]]
        if self.pending is not None:
            self.pending.result()
        self.pending = self.pool.submit(self._write, self.written, count, chunk)
        self.written, self.buffered = self.written + count, self.buffered - count

    def _write(self, start: int, count: int, chunk: dict[str, np.ndarray]) -> None:
        for name, x in chunk.items():
            self.arrays[name][start:start + count] = x[:count]


def _write(tmp: Path, episodes: list[EpisodePlan], source: Source, encoder: ImageEncoder,
           batch_size: int, dims: dict, token_dtype: str, on_frames: Callable[[int], None], prep_threads: int) -> None:
    """The shard's arrays under `tmp`, marked complete last."""
    import zarr

    num_frames = sum(ep.length for ep in episodes)
    group = zarr.open_group(tmp, mode="w")
    specs = v2.frame_arrays(token_dtype)
    arrays = {s.name: group.create_array(s.name, **v2.array_layout(s, num_frames, dims)) for s in specs}

    low_dim = {name: [] for name in LOW_DIM}
    with ThreadPoolExecutor(1) as write_pool:
        blocks = _BlockWriter(arrays, [s.name for s in specs if s.name not in LOW_DIM], write_pool)
        batches = _segments(episodes, source, batch_size, low_dim)
        for images, target_p, target_w in ordered_map(_prepare, batches, prep_threads, ahead=prep_threads + 1,
                                                      name="preprocess"):
            blocks.add({**_stored_tokens(encoder.encode(images), token_dtype), "rgb_target/primary": target_p,
                        "rgb_target/wrist": target_w})
            on_frames(len(target_p))
        blocks.finish()
    for name, parts in low_dim.items():
        arrays[name][:] = np.concatenate(parts).astype(np.float32)
    group.attrs.update({"num_frames": num_frames, "episodes": [ep.episode_index for ep in episodes]})
    group.attrs.update({"files": data_files(tmp), "complete": True})  # last: the shard's commit record
