"""Windows over one or more caches, and the datasets that turn them into batches (docs/ARCHITECTURE.md,
"Observation / batch contract"). DESIGN.md, "Window": context u .. u+C-1, current step i = u+C-1, actions
a_i .. a_{i+H-1}, RGB targets at i+H. Windows are derived from episode lengths, so any C and H work on any cache."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from cache_schemas import Cache, CacheError, open_cache, v1

NORMALIZED_STATS = ("action", "state_ee", "state_gripper", "state_joint")
# Small arrays: a Zarr read costs ~1-2 ms whatever its size, so window mode reads them once per episode and
# process (~60 bytes a frame: 40 MB for all of libero_90) instead of once per window.
LOW_DIM = ("state/ee", "state/gripper", "action")


@dataclass(frozen=True)
class Geometry:
    context_steps: int = 3
    horizon: int = 7

    @property
    def span(self) -> int:
        return self.context_steps + self.horizon

    def reads(self) -> list[tuple[str, str, int, int]]:
        """(cache array, batch key, first frame relative to the window start u, number of frames)."""
        c, h = self.context_steps, self.horizon
        return [("image_tokens/primary", "primary_tokens", 0, c), ("image_tokens/wrist", "wrist_tokens", 0, c),
                ("state/ee", "state_ee", 0, c), ("state/gripper", "state_gripper", 0, c),
                ("action", "actions", c - 1, h),
                ("rgb_target/primary", "rgb_primary", c + h - 1, 1), ("rgb_target/wrist", "rgb_wrist", c + h - 1, 1)]

    def ranges(self, first: int, stop: int) -> dict[str, tuple[int, int]]:
        """Frame range of each array covering the windows with starts first .. stop-1."""
        return {a: (first + o, stop - 1 + o + n) for a, _, o, n in self.reads()}

    def starts(self, length: int) -> np.ndarray:
        return np.arange(max(0, length - self.span + 1), dtype=np.int64)


def encoder_key(encoders: dict) -> dict:
    """What makes two caches' tokens interchangeable: image model name, weight checksums and widths. Text
    encoder names are left out on purpose: a local directory's path differs between machines."""
    image, text = encoders["image"], encoders["text"]
    return {"image": {k: image[k] for k in ("name", "checksum", "token_dim", "num_tokens")},
            "text": {k: text[k] for k in ("checksum", "dim")}}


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
    return caches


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


class WindowIndex:
    """Every full window of every episode of every cache, with its split, as flat numpy columns.
    An episode is identified by its row `ep` in this index (cache + episode_index)."""

    def __init__(self, caches: Sequence[Cache], geometry: Geometry):
        self.caches, self.geometry = list(caches), geometry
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

    def windows(self, split: str) -> np.ndarray:
        """Window ids of a split, in table order."""
        return np.flatnonzero(self.window_split == split)

    def episodes_of(self, split: str) -> np.ndarray:
        return np.flatnonzero((self.episodes["split"] == split) & (self.windows_per_episode > 0))

    def read(self, ep: int, name: str, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) of array `name` of episode row `ep`: one cache read."""
        cache = self.caches[int(self.episodes["cache"][ep])]
        return cache.frames(int(self.episodes["episode_index"][ep]), name, start, stop)

    def low_dim(self, ep: int) -> dict[str, np.ndarray]:
        """The LOW_DIM arrays of a whole episode, read on first use in this process."""
        key = (os.getpid(), ep)
        if key not in self._low_dim:
            n = int(self.episodes["length"][ep])
            self._low_dim[key] = {a: self.read(ep, a, 0, n) for a in LOW_DIM}
        return self._low_dim[key]

    def text_embeds(self, ep: int) -> np.ndarray:
        return self.caches[self.episodes["cache"][ep]].text_embeds[self.episodes["task_index"][ep]]

    def frame_bytes(self) -> dict[str, int]:
        """Bytes per frame of each array a window reads."""
        specs, dims = {s.name: s for s in v1.FRAME_ARRAYS}, {**self.caches[0].dims, "F": 1}
        return {a: int(np.prod(v1.concrete_shape(specs[a], dims))) * np.dtype(specs[a].dtype).itemsize
                for a, *_ in self.geometry.reads()}


def window_sample(index: WindowIndex, ep: int, u: int, frames: Callable[[str, int, int], np.ndarray]
                  ) -> dict[str, torch.Tensor]:
    """One window as batch-contract tensors; `frames(array, start, stop)` supplies the episode's frames
    (a cache read per array in window mode, a slice of the buffered episode in episode mode)."""
    out = {key: torch.from_numpy(np.ascontiguousarray(frames(a, u + o, u + o + n)))
           for a, key, o, n in index.geometry.reads()}
    out["rgb_target"] = torch.cat([out.pop("rgb_primary")[0], out.pop("rgb_wrist")[0]])
    out["text_embeds"] = torch.from_numpy(index.text_embeds(ep))
    return out


class WindowDataset(torch.utils.data.Dataset):
    """Map-style: window id -> one sample, one slice read per image-token and RGB-target array (LOW_DIM
    arrays come from the per-episode memo)."""

    def __init__(self, index: WindowIndex):
        self.index = index

    def __len__(self) -> int:
        return len(self.index.window_start)

    def __getitem__(self, w: int) -> dict[str, torch.Tensor]:
        ep, u = int(self.index.window_episode[w]), int(self.index.window_start[w])
        low = self.index.low_dim(ep)
        return window_sample(self.index, ep, u,
                             lambda a, lo, hi: low[a][lo:hi] if a in low else self.index.read(ep, a, lo, hi))


class EpisodeDataset(torch.utils.data.Dataset):
    """Map-style: episode row -> the frames all its windows need, one read per array (each frame read once)."""

    def __init__(self, index: WindowIndex):
        self.index = index

    def __len__(self) -> int:
        return len(self.index.episodes["length"])

    def __getitem__(self, ep: int) -> dict[str, torch.Tensor]:
        n = int(self.index.windows_per_episode[ep])
        return {a: torch.from_numpy(self.index.read(ep, a, lo, hi))
                for a, (lo, hi) in self.index.geometry.ranges(0, n).items()}


def buffered_sample(index: WindowIndex, ep: int, u: int, episode: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A window cut from a buffered episode (EpisodeDataset item): ranges start at each array's offset."""
    first = index.geometry.ranges(0, 1)
    return window_sample(index, ep, u, lambda a, lo, hi: episode[a][lo - first[a][0]:hi - first[a][0]].numpy())
