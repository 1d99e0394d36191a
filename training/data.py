"""Windows over one or more caches, and the datasets that turn them into batches (docs/ARCHITECTURE.md,
"Observation / batch contract"). docs/DESIGN.md, "Window": context u .. u+C-1, current step i = u+C-1, actions
a_i .. a_{i+H-1}, RGB targets at i+H. Windows are derived from episode lengths, so any C and H work on any cache."""

from __future__ import annotations

import math
import os
import threading
import weakref
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch

from cache_schemas import Cache, CacheError, open_cache, v2
from common.window import CONTEXT_STEPS, HORIZON
from model.batch import ACTIONS, PRIMARY_TOKENS, RGB_TARGET, STATE_EE, STATE_GRIPPER, TEXT_EMBEDS, WRIST_TOKENS

NORMALIZED_STATS = ("action", "state_ee", "state_gripper", "state_joint")
# Small arrays: a Zarr read has a fixed cost far above these arrays' bytes, so window mode reads them once per
# episode and process (~60 bytes a frame: 40 MB for all of libero_90) instead of once per window.
LOW_DIM = ("state/ee", "state/gripper", "action")


class FrameRead(NamedTuple):
    """One cache array's frames in a window: `count` frames from `offset` past the window start u."""

    array: str  # cache array, e.g. "image_tokens/primary"
    key: str  # the batch key it fills (the two RGB halves are joined into RGB_TARGET later)
    offset: int
    count: int


@dataclass(frozen=True)
class Geometry:
    """Which frames a window reads. pad_start adds the C - 1 windows per episode whose context begins before
    the episode, its missing frames read as the episode's first: the contexts the evaluator builds at an
    episode's first steps ([f0, f0, f0] at step 0), with actions a_0 .. and the RGB target still at i + H.
    The episode's end is not padded: every action chunk and RGB target is a recorded one."""
    context_steps: int = CONTEXT_STEPS
    horizon: int = HORIZON
    pad_start: bool = False

    @property
    def span(self) -> int:
        return self.context_steps + self.horizon

    @property
    def first_start(self) -> int:
        """The start u of an episode's first window: 1 - C when start-padded (its current step i = 0)."""
        return 1 - self.context_steps if self.pad_start else 0

    def clamp(self, first: int, n: int) -> tuple[int, int, int]:
        """Frames first .. first + n - 1 of an episode as (lo, hi, pad): read frames [lo, hi) into the last
        n - pad of the n slots, and repeat frame lo in the first pad (`repeat_first`), the frames before 0."""
        pad = min(n, max(0, -first))
        return first + pad, first + n, pad

    def reads(self) -> list[FrameRead]:
        """What a window reads of each cache array, relative to its start u."""
        c, h = self.context_steps, self.horizon
        return [FrameRead("image_tokens/primary", PRIMARY_TOKENS, 0, c),
                FrameRead("image_tokens/wrist", WRIST_TOKENS, 0, c),
                FrameRead("state/ee", STATE_EE, 0, c), FrameRead("state/gripper", STATE_GRIPPER, 0, c),
                FrameRead("action", ACTIONS, c - 1, h),
                FrameRead("rgb_target/primary", "rgb_primary", c + h - 1, 1),
                FrameRead("rgb_target/wrist", "rgb_wrist", c + h - 1, 1)]

    def ranges(self, first: int, stop: int) -> dict[str, tuple[int, int]]:
        """Frame range of each array covering the windows with starts first .. stop-1."""
        return {r.array: (first + r.offset, stop - 1 + r.offset + r.count) for r in self.reads()}

    def starts(self, length: int) -> np.ndarray:
        return np.arange(self.first_start, max(self.first_start, length - self.span + 1), dtype=np.int64)


def repeat_first(slot: np.ndarray, pad: int) -> None:
    """The frames of a start-padded window before its episode: copies of the first frame read (Geometry.clamp)."""
    slot[:pad] = slot[pad]


def encoder_key(encoders: dict) -> dict:
    """What makes two caches' tokens interchangeable: image model name, weight checksums and widths. Text
    encoder names are left out on purpose: a local directory's path differs between machines. A part a record
    lacks (a stranger's checkpoint) reads as None, so the comparison names it."""
    image, text = ({**encoders[part]} if isinstance(encoders.get(part), dict) else {} for part in ("image", "text"))
    return {"image": {k: image.get(k) for k in ("name", "checksum", "token_dim", "num_tokens")},
            "text": {k: text.get(k) for k in ("checksum", "dim")}}


def open_caches(paths: Sequence[Path]) -> list[Cache]:
    """Opens (and validates) every cache; several caches must come from the same frozen encoders."""
    if not paths:
        raise CacheError("no cache given: pass --cache DIR (repeatable)")
    caches = [open_cache(Path(p)) for p in paths]
    first = encoder_key(caches[0].encoders)
    for c in caches[1:]:
        if encoder_key(c.encoders) != first:
            raise CacheError(f"{c.root} was built with other frozen encoders than {caches[0].root} "
                             f"({encoder_key(c.encoders)} vs {first}); caches trained together must share them")
        if c.token_dtype != caches[0].token_dtype:  # one batch holds windows of every cache
            raise CacheError(f"{c.root} stores {c.token_dtype} image tokens, {caches[0].root} {caches[0].token_dtype}; "
                             f"caches trained together must store them alike (rebuild one with --token-dtype)")
    return caches


def task_instructions(caches: Sequence[Cache]) -> dict[str, str]:
    """Task name -> the instruction the caches embed for it, over all caches: what the evaluator must give the
    policy. A task instructed differently by two caches is an error, since evaluation gives it one instruction."""
    out: dict[str, str] = {}
    for c in caches:
        for name, text in c.task_instructions.items():
            if out.setdefault(name, text) != text:
                raise CacheError(f"task {name} is instructed {text!r} in {c.root} but {out[name]!r} in an earlier "
                                 f"cache; caches trained together must agree on each task's instruction")
    return out


def pooled_stats(caches: Sequence[Cache]) -> dict:
    """Count-weighted pooling of the per-cache train statistics (exact mean and population variance)."""
    if len(caches) == 1:
        return caches[0].stats
    out = {}
    for key in NORMALIZED_STATS:
        parts = [c.stats[key] for c in caches]
        n = np.array([p["count"] for p in parts], np.float64)[:, None]
        mean = np.array([p["mean"] for p in parts])
        var = np.array([p["std"] for p in parts]) ** 2
        pooled_mean = (n * mean).sum(0) / n.sum()
        pooled_var = (n * (var + (mean - pooled_mean) ** 2)).sum(0) / n.sum()
        out[key] = {"mean": pooled_mean.tolist(), "std": np.sqrt(pooled_var).tolist(),
                    "min": np.min([p["min"] for p in parts], 0).tolist(),
                    "max": np.max([p["max"] for p in parts], 0).tolist(), "count": int(n.sum())}
    out["split"] = "pooled: " + ", ".join(str(c.stats.get("split", "?")) for c in caches)
    return out


class HostMemory:
    """Recycled CPU memory for batches and episode buffers: a buffer goes back to the pool when the last tensor
    viewing it is freed (torch.from_numpy keeps the array alive exactly that long), so reuse is never visible
    to a consumer. Fresh memory costs a page fault per 4 KiB on first touch, a large share of a batch's cost;
    CUDA's pinned memory is recycled by torch's caching host allocator instead. Sizes are rounded up to one of
    eight classes per power of two (at most 1/8 unused), so buffers of episodes of different lengths recycle."""

    def __init__(self, keep: int = 16):
        # re-entrant: a garbage collection inside `empty`'s locked section may run `_release` in this thread
        self.keep, self.free, self.lock = keep, defaultdict(list), threading.RLock()

    @staticmethod
    def size_class(nbytes: int) -> int:
        step = 1 << max(0, nbytes.bit_length() - 4)
        return -(-nbytes // step) * step

    def empty(self, shape: tuple, dtype: torch.dtype) -> torch.Tensor:
        nbytes = math.prod(shape) * dtype.itemsize
        size = self.size_class(nbytes)
        with self.lock:
            raw = self.free[size].pop() if self.free[size] else np.empty(size, np.uint8)
        array = raw[:nbytes].view(torch.empty(0, dtype=dtype).numpy().dtype).reshape(shape)
        weakref.finalize(array, self._release, size, raw)
        return torch.from_numpy(array)

    def _release(self, size: int, raw: np.ndarray) -> None:
        with self.lock:
            if len(self.free[size]) < self.keep:
                self.free[size].append(raw)


class WindowIndex:
    """Every full window of every episode of every cache, with its split, as flat numpy columns.
    An episode is identified by its row `ep` in this index (cache + episode_index).

    Windows are read as stored (`reads`: the geometry's arrays, plus the scales of int8 tokens) and become
    batch-contract values in `decode`, on whatever device the batch is: the training device."""

    def __init__(self, caches: Sequence[Cache], geometry: Geometry):
        self.caches, self.geometry = list(caches), geometry
        self.scaled = [r.array for r in geometry.reads() if r.array.startswith("image_tokens/")
                       and self.caches[0].token_dtype == "int8"]
        self.reads = [*geometry.reads(), *(FrameRead(v2.scales_name(r.array), f"{r.key}_scales", r.offset, r.count)
                                           for r in geometry.reads() if r.array in self.scaled)]
        self.preprocessing = self.caches[0].manifest["preprocessing"]
        cols = {k: [] for k in ("cache", "episode_index", "length", "task_index", "split")}
        for ci, c in enumerate(self.caches):
            e = c.episodes
            cols["cache"].append(np.full(len(e["episode_index"]), ci, np.int64))
            for k in ("episode_index", "length", "task_index"):
                cols[k].append(e[k].astype(np.int64))
            cols["split"].append(np.asarray(e["split"]).astype(str))
        self.episodes = {k: np.concatenate(v) for k, v in cols.items()}
        starts = [geometry.starts(int(n)) for n in self.episodes["length"]]
        self.window_episode = np.concatenate([np.full(len(s), ep, np.int64) for ep, s in enumerate(starts)])
        self.window_start = np.concatenate(starts)
        self.window_split = self.episodes["split"][self.window_episode]
        self.windows_per_episode = np.array([len(s) for s in starts], np.int64)
        self._low_dim: dict[tuple, dict] = {}
        self.memory = HostMemory()

    def windows(self, split: str) -> np.ndarray:
        """Window ids of a split, in table order."""
        return np.flatnonzero(self.window_split == split)

    def episodes_of(self, split: str) -> np.ndarray:
        return np.flatnonzero((self.episodes["split"] == split) & (self.windows_per_episode > 0))

    def ranges(self, first: int, stop: int) -> dict[str, tuple[int, int]]:
        """Geometry.ranges of every array in `reads` (an int8 token array's scales: the tokens' range)."""
        out = self.geometry.ranges(first, stop)
        return out | {v2.scales_name(a): out[a] for a in self.scaled}

    def read(self, ep: int, name: str, start: int, stop: int, out: np.ndarray | None = None) -> np.ndarray:
        """Frames [start, stop) of array `name` of episode row `ep` as stored: one cache read (into `out`)."""
        cache = self.caches[int(self.episodes["cache"][ep])]
        return cache.raw_frames(int(self.episodes["episode_index"][ep]), name, start, stop, out=out)

    def decode(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A batch as read (`WindowBatches(raw=True)`) -> the batch contract, on the batch's device: int8
        tokens dequantized, uint8 RGB targets normalized (both float16, the dtype version 1 stored)."""
        out = dict(batch)
        for key in [k for k in batch if f"{k}_scales" in batch]:
            out[key] = v2.dequantize_tokens(out[key], out.pop(f"{key}_scales")).to(torch.float16)
        if RGB_TARGET in out and out[RGB_TARGET].dtype == torch.uint8:
            out[RGB_TARGET] = v2.normalize_targets(out[RGB_TARGET], self.preprocessing).to(torch.float16)
        return out

    def low_dim(self, ep: int) -> dict[str, np.ndarray]:
        """The LOW_DIM arrays of a whole episode, read on first use in this process."""
        key = (os.getpid(), ep)
        if key not in self._low_dim:
            n = int(self.episodes["length"][ep])
            self._low_dim[key] = {a: self.read(ep, a, 0, n) for a in LOW_DIM}
        return self._low_dim[key]

    def text_embeds(self, ep: int) -> np.ndarray:
        return self.caches[self.episodes["cache"][ep]].text_embeds[self.episodes["task_index"][ep]]

    def frame_fields(self) -> dict[str, tuple[tuple, torch.dtype]]:
        """(shape, dtype) of one stored frame of each array a window reads."""
        specs, dims = self.caches[0].specs, {**self.caches[0].dims, "F": 1}
        return {r.array: (v2.concrete_shape(specs[r.array], dims)[1:], getattr(torch, specs[r.array].dtype))
                for r in self.reads}

    def frame_bytes(self) -> dict[str, int]:
        """Bytes per frame of each array a window reads."""
        return {a: math.prod(shape) * dtype.itemsize for a, (shape, dtype) in self.frame_fields().items()}


# The RGB target of a window is both cameras' patches, primary first: Geometry.reads() key -> half of it.
TARGET_HALVES = {"rgb_primary": 0, "rgb_wrist": 1}


class WindowBatches:
    """Micro-batches, allocated whole (pinned for CUDA) and filled in place: the cache reader writes each
    window's frames straight into its slot, so there are no per-sample tensors and no collate. One slice read
    per image-token and RGB-target array per window; the LOW_DIM arrays come from the per-episode memo.
    `raw`: batches as stored, for `WindowIndex.decode` on the training device (the trainer's loader); else in
    the batch contract, decoded here."""

    def __init__(self, index: WindowIndex, raw: bool = False):
        self.index, self.frame, self.memory, self.raw = index, index.frame_fields(), index.memory, raw
        text = index.caches[0].text_embeds
        self.text = (text.shape[1:], torch.from_numpy(text[:0]).dtype)

    def sample_fields(self) -> dict[str, tuple[tuple, torch.dtype]]:
        """Batch key -> (shape of one sample, dtype)."""
        fields = {}
        for r in self.index.reads:
            shape, dtype = self.frame[r.array]
            if r.key in TARGET_HALVES:
                fields[RGB_TARGET] = ((2 * shape[0], *shape[1:]), dtype)
            else:
                fields[r.key] = ((r.count, *shape), dtype)
        return fields | {TEXT_EMBEDS: self.text}

    def empty(self, n: int, pin: bool = False) -> dict[str, torch.Tensor]:
        fields = self.sample_fields().items()
        if pin:
            return {k: torch.empty((n, *shape), dtype=dtype, pin_memory=True) for k, (shape, dtype) in fields}
        return {k: self.memory.empty((n, *shape), dtype) for k, (shape, dtype) in fields}

    def slots(self, arrays: dict[str, np.ndarray], j: int) -> dict[str, np.ndarray]:
        """Geometry.reads() key -> where window j of a batch (as numpy views) keeps those frames."""
        out = {}
        for key in (r.key for r in self.index.reads):
            if key in TARGET_HALVES:
                r, h = arrays[RGB_TARGET].shape[1] // 2, TARGET_HALVES[key]
                out[key] = arrays[RGB_TARGET][j:j + 1, h * r:(h + 1) * r].reshape(1, r, -1)
            else:
                out[key] = arrays[key][j]
        return out

    def fill(self, windows: Sequence[int], pin: bool = False) -> dict[str, torch.Tensor]:
        """The micro-batch of window ids `windows`, read from the cache (the LOW_DIM arrays from the memo)."""
        def read(ep: int, u: int, slots: dict[str, np.ndarray]) -> None:
            low = self.index.low_dim(ep)
            for r in self.index.reads:
                lo, hi, pad = self.index.geometry.clamp(u + r.offset, r.count)
                if r.array in low:
                    np.copyto(slots[r.key][pad:], low[r.array][lo:hi])
                else:
                    self.index.read(ep, r.array, lo, hi, out=slots[r.key][pad:])
                repeat_first(slots[r.key], pad)
        return self._assemble(windows, pin, read)

    def take(self, windows: Sequence[int], frames: dict[str, np.ndarray], base: dict[str, np.ndarray],
             pin: bool = False) -> dict[str, torch.Tensor]:
        """The micro-batch of `windows` copied from arrays holding episodes' frames back to back in memory
        (`training.loader.EpisodeFrames`), frame f of episode row ep of array a at row base[a][ep] + f: one
        slice copy per array and window, numpy's: one thread per loader thread (a gather by index fanned out to
        torch's thread pool ran several times slower on a loaded CPU)."""
        def copy(ep: int, u: int, slots: dict[str, np.ndarray]) -> None:
            for r in self.index.reads:
                (lo, hi, pad), row = self.index.geometry.clamp(u + r.offset, r.count), base[r.array][ep]
                np.copyto(slots[r.key][pad:], frames[r.array][row + lo:row + hi])
                repeat_first(slots[r.key], pad)
        return self._assemble(windows, pin, copy)

    def _assemble(self, windows: Sequence[int], pin: bool, copy_window) -> dict[str, torch.Tensor]:
        """A batch allocated whole; `copy_window(ep, u, slots)` writes window (ep, u)'s frames into its slots."""
        batch = self.empty(len(windows), pin)
        arrays = {k: v.numpy() for k, v in batch.items()}
        for j, w in enumerate(windows):
            ep = int(self.index.window_episode[w])
            copy_window(ep, int(self.index.window_start[w]), self.slots(arrays, j))
            arrays[TEXT_EMBEDS][j] = self.index.text_embeds(ep)
        return batch if self.raw else self.index.decode(batch)
