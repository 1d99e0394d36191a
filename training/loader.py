"""Micro-batch iterators over a DataOrder, from any position of an epoch.

window mode: a DataLoader over WindowDataset, one slice read per array per window (a window's C context frames
  are read again by the C-1 windows that overlap it).
episode mode: a DataLoader over EpisodeDataset loads whole episodes in workers (each frame read once per pass);
  the main process cuts the windows of a buffer of episodes in the shuffled order."""

from __future__ import annotations

from typing import Iterator

import torch
from torch.utils.data import DataLoader, default_collate

from training.data import LOW_DIM, EpisodeDataset, WindowDataset, WindowIndex, buffered_sample
from training.order import DataOrder

Batch = dict[str, torch.Tensor]


def _loader(dataset, sampler, batch_size, workers: int, pin: bool) -> DataLoader:
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, pin_memory=pin,
                      prefetch_factor=4 if workers else None, persistent_workers=False)


def micro_batches(order: DataOrder, epoch: int, start: int, workers: int = 0, pin: bool = False
                  ) -> Iterator[Batch]:
    """This rank's micro-batches of `epoch`, beginning with micro-batch number `start` of the epoch."""
    first = start * order.batch_size
    if order.mode == "window":
        stream = order.window_stream(epoch)[first:]
        yield from _loader(WindowDataset(order.index), stream.tolist(), order.batch_size, workers, pin)
        return
    groups = []
    for eps, windows in order.episode_groups(epoch):
        if first >= len(windows):  # a whole buffer before the start position: never loaded
            first -= len(windows)
            continue
        groups.append((eps, windows[first:]))
        first = 0
    yield from _episode_batches(order.index, groups, order.batch_size, workers, pin)


def _episode_batches(index: WindowIndex, groups, batch_size: int, workers: int, pin: bool) -> Iterator[Batch]:
    episodes = iter(_loader(EpisodeDataset(index), [int(e) for eps, _ in groups for e in eps], None, workers, False))
    pending: list[Batch] = []
    for eps, windows in groups:
        buffer = {int(e): next(episodes) for e in eps}
        for w in windows:
            ep = int(index.window_episode[w])
            pending.append(buffered_sample(index, ep, int(index.window_start[w]), buffer[ep]))
            if len(pending) == batch_size:
                batch = default_collate(pending)
                pending = []
                yield {k: v.pin_memory() for k, v in batch.items()} if pin else batch


def eval_batches(index: WindowIndex, batch_size: int, max_batches, workers: int = 0, pin: bool = False
                 ) -> Iterator[Batch]:
    """Val split windows in table order (the same batches at every evaluation)."""
    windows = index.windows("val")
    if max_batches is not None:
        windows = windows[:max_batches * batch_size]
    return iter(_loader(WindowDataset(index), windows.tolist(), batch_size, workers, pin))


def bytes_per_window(index: WindowIndex, mode: str) -> float:
    """Bytes read from the cache per training window, over the train split, in either mode."""
    geometry, frame = index.geometry, index.frame_bytes()
    eps = index.episodes_of("train")
    windows = float(index.windows_per_episode[eps].sum())
    if mode == "window":  # image tokens and targets per window, LOW_DIM arrays once per episode
        per_window = sum(frame[a] * n for a, _, _, n in geometry.reads() if a not in LOW_DIM)
        return per_window + sum(frame[a] for a in LOW_DIM) * index.episodes["length"][eps].sum() / windows
    return sum(frame[a] * (hi - lo) for ep in eps
               for a, (lo, hi) in geometry.ranges(0, int(index.windows_per_episode[ep])).items()) / windows
