"""Micro-batch iterators over a DataOrder, from any position of an epoch.

window mode: a DataLoader over WindowDataset, one slice read per image-token / RGB-target array per window (a
  context frame is read again by each of the C windows that hold it).
episode mode: a DataLoader over EpisodeDataset loads whole episodes in workers (each frame read once per pass);
  a thread of the main process cuts the windows of a buffer of episodes in the shuffled order."""

from __future__ import annotations

import queue
import threading
from typing import Iterator

import torch
from torch.utils.data import DataLoader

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
    yield from in_background(_episode_batches(order.index, groups, order.batch_size, workers, pin))


def _episode_batches(index: WindowIndex, groups, batch_size: int, workers: int, pin: bool) -> Iterator[Batch]:
    episodes = iter(_loader(EpisodeDataset(index), [int(e) for eps, _ in groups for e in eps], None, workers, False))
    pending: list[Batch] = []
    for eps, windows in groups:
        buffer = {int(e): next(episodes) for e in eps}
        for w in windows:
            ep = int(index.window_episode[w])
            pending.append(buffered_sample(index, ep, int(index.window_start[w]), buffer[ep]))  # views
            if len(pending) == batch_size:
                yield _stack(pending, pin)
                pending = []


def _stack(samples: list[Batch], pin: bool) -> Batch:
    """default_collate with one copy: straight into (pinned) batch memory."""
    out = {}
    for k, first in samples[0].items():
        dest = torch.empty((len(samples), *first.shape), dtype=first.dtype, pin_memory=pin)
        out[k] = torch.stack([s[k] for s in samples], out=dest)
    return out


def in_background(batches: Iterator[Batch], depth: int = 4) -> Iterator[Batch]:
    """Runs an iterator in a thread, `depth` items ahead: episode mode cuts and copies its windows there
    (torch copies release the GIL) while the training step runs."""
    items: queue.Queue = queue.Queue(depth)
    stop, end = threading.Event(), object()

    def produce() -> None:
        try:
            for item in batches:
                while not stop.is_set():
                    try:
                        items.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            items.put(end)
        except BaseException as e:  # re-raised in the consumer
            items.put(e)

    threading.Thread(target=produce, daemon=True, name="episode-batches").start()
    try:
        while (item := items.get()) is not end:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()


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
