"""The one cache reader: opens a cache, validates it, and serves frame slices to stage two or to a user's own
ablation: `frames` in the values of the batch contract (normalized RGB targets, float tokens: what version 1
stored), `raw_frames` as stored (the training loader's fast path, decoded on the training device). Zarr groups
are opened lazily per process, so a reader can be handed to DataLoader workers."""

from __future__ import annotations

import os
import threading
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from cache_schemas import v1, v2
from cache_schemas.shard_reader import FrameArray, open_frame_array
from cache_schemas.validate import CacheError, check_manifest, check_shard, check_table, check_tables, read_manifest


def read_table(path: Path) -> dict[str, np.ndarray]:
    """A parquet table's columns; a file that is missing, is no parquet or holds nested columns is refused
    naming it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
        return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    except FileNotFoundError:
        raise CacheError(f"{path}: missing; the cache is incomplete: run the `worlddit cache` command again") from None
    except (pa.ArrowException, OSError, ValueError, TypeError) as e:
        raise CacheError(f"{path}: not a readable table ({type(e).__name__}: {str(e)[:200]})") from None


class Cache:
    """A validated cache directory. `frames(episode, name, start, stop)` reads frames [start, stop) of an episode."""

    def __init__(self, root: Path, deep: bool = False):
        self.root = Path(root)
        manifest_path = self.root / v1.MANIFEST
        if not manifest_path.is_file():
            unfinished = (self.root / v1.BUILD_CONFIG).is_file()
            raise CacheError(f"{self.root}: no {v1.MANIFEST}; " + (
                "the build did not finish: run the same `worlddit cache` command again to complete it" if unfinished
                else "not a WorldDiT cache directory"))
        self.manifest = read_manifest(manifest_path)
        check_manifest(self.manifest, manifest_path)
        self.dims = v2.dims(v1.dims_from_manifest(self.manifest))
        self.token_dtype = v2.token_dtype_of(self.manifest)
        self.specs = {s.name: s for s in v2.frame_arrays(self.token_dtype)}
        self.episodes = read_table(self.root / v1.EPISODES)
        self.windows = read_table(self.root / v1.WINDOWS)
        tasks = read_table(self.root / v1.TASKS)
        for table, spec, name in ((self.episodes, v1.EPISODE_COLUMNS, v1.EPISODES),
                                  (self.windows, v1.WINDOW_COLUMNS, v1.WINDOWS), (tasks, v1.TASK_COLUMNS, v1.TASKS)):
            check_table(table, spec, f"{self.root / name}")
        check_tables(self.episodes, self.windows, tasks, self.manifest, self.root)
        self.instructions = [str(s) for s in tasks["instruction"][np.argsort(tasks["task_index"])]]
        self._groups: dict[int, object] = {}
        self._arrays: dict[tuple[int, str], object] = {}
        self._pid = os.getpid()
        self._lock = threading.Lock()  # the training loader reads from several threads
        problems = self.check_shards(deep=deep)
        if problems:
            more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
            raise CacheError(f"{self.root}: damaged or incomplete shards: {'; '.join(problems[:3])}{more}; "
                             f"`worlddit inspect` lists them, the cache command with --repair rebuilds them")

    # ---- identity and statistics ------------------------------------------------------------------------
    suite = property(lambda self: self.manifest["suite"])
    stats = property(lambda self: self.manifest["stats"])
    encoders = property(lambda self: self.manifest["encoders"])
    token_dim = property(lambda self: self.dims["D"])
    text_dim = property(lambda self: self.dims["E"])
    num_episodes = property(lambda self: len(self.episodes["episode_index"]))

    @cached_property
    def task_instructions(self) -> dict[str, str]:
        """LIBERO task name (v1.episode_task_names) -> the instruction its text embedding encodes."""
        e = self.episodes
        return {name: self.instructions[int(t)] for name, t in zip(v1.episode_task_names(e), e["task_index"])}

    @cached_property
    def text_embeds(self) -> np.ndarray:
        import zarr

        try:
            arr = zarr.open_group(self.root / v1.TEXT, mode="r")[v1.TEXT_ARRAY.name][...]
        except Exception as e:  # zarr's errors for a missing, damaged or foreign group
            raise CacheError(f"{self.root / v1.TEXT}: unreadable text embeddings ({type(e).__name__}: "
                             f"{str(e)[:200]})") from None
        if arr.shape != (len(self.instructions), self.dims["E"]):
            raise CacheError(f"{self.root / v1.TEXT}: text_embeds {arr.shape}, expected "
                             f"({len(self.instructions)}, {self.dims['E']})")
        return arr

    # ---- shards -----------------------------------------------------------------------------------------
    def shard_frames(self) -> dict[int, int]:
        """shard -> number of frames, from the episodes table."""
        out: dict[int, int] = {}
        for shard, length in zip(self.episodes["shard"], self.episodes["length"]):
            out[int(shard)] = out.get(int(shard), 0) + int(length)
        return out

    def shard_dir(self, shard: int) -> Path:
        return self.root / v1.SHARDS / v1.shard_name(shard)

    def check_shards(self, deep: bool = False, progress=None) -> list[str]:
        problems = []
        for shard, frames in (progress or (lambda x: x))(list(self.shard_frames().items())):
            path = self.shard_dir(shard)
            if not path.is_dir():
                problems.append(f"{path.name}: missing")
                continue
            try:
                group = self.group(shard)
            except Exception as e:  # zarr's errors for metadata that is not a Zarr group's
                problems.append(f"{path.name}: unreadable ({type(e).__name__}: {str(e)[:200]})")
                continue
            problems += check_shard(group, path, frames, self.specs.values(), self.dims, deep=deep)
        return problems

    def group(self, shard: int):
        import zarr

        if os.getpid() != self._pid:  # forked into another process: open our own handles
            self._groups, self._arrays, self._pid, self._lock = {}, {}, os.getpid(), threading.Lock()
        with self._lock:
            if shard not in self._groups:
                self._groups[shard] = zarr.open_group(self.shard_dir(shard), mode="r")
            return self._groups[shard]

    def episode(self, episode_index: int) -> tuple[int, int, int]:
        """(shard, offset of its first frame in the shard, length)."""
        row = self._row_of[episode_index]
        e = self.episodes
        return int(e["shard"][row]), int(e["offset"][row]), int(e["length"][row])

    @cached_property
    def _row_of(self) -> dict[int, int]:
        return {int(ep): row for row, ep in enumerate(self.episodes["episode_index"])}

    def frames(self, episode_index: int, name: str, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) of one episode from array `name` in the values of the batch contract, as
        version 1 stored them: RGB targets normalized (float16), image tokens float16 (int8 dequantized)."""
        raw = torch.from_numpy(self.raw_frames(episode_index, name, start, stop))
        if name.startswith("rgb_target/"):
            return v2.normalize_targets(raw, self.manifest["preprocessing"]).to(torch.float16).numpy()
        if name.startswith("image_tokens/") and self.token_dtype == "int8":
            scales = torch.from_numpy(self.raw_frames(episode_index, v2.scales_name(name), start, stop))
            return v2.dequantize_tokens(raw, scales).to(torch.float16).numpy()
        return raw.numpy()

    def raw_frames(self, episode_index: int, name: str, start: int, stop: int, out: np.ndarray | None = None
                   ) -> np.ndarray:
        """Frames [start, stop) of one episode from array `name` as stored (one read call); with `out` (a
        C-contiguous array of the frames' shape and dtype, e.g. a slot of a batch), read into it without
        another copy."""
        shard, offset, length = self.episode(episode_index)
        if not 0 <= start <= stop <= length:
            raise IndexError(f"episode {episode_index}: frames [{start}, {stop}) outside [0, {length})")
        array = self.array(shard, name)
        if isinstance(array, FrameArray):
            if out is None:
                return array[offset + start:offset + stop]
            return array.read_into(offset + start, offset + stop, out)
        frames = array[offset + start:offset + stop]  # Zarr
        if out is None:
            return frames
        out[...] = frames
        return out

    def array(self, shard: int, name: str):
        """Array `name` of a shard, sliceable along frames: the direct shard reader where the layout is the
        cache's, else Zarr. Handles are kept (opening one costs far more than a read) and reopened after a fork."""
        group = self.group(shard)  # also resets the handles after a fork
        with self._lock:
            if (shard, name) not in self._arrays:
                self._arrays[shard, name] = open_frame_array(self.shard_dir(shard) / name) or group[name]
            return self._arrays[shard, name]


def open_cache(root: Path, deep: bool = False) -> Cache:
    """Open and validate a cache (deep=True also reads every chunk and checks its crc32c)."""
    return Cache(root, deep=deep)
