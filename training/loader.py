"""Micro-batch iterators over a DataOrder, from any position of an epoch.

Loading is reads and copies, both of which release the GIL (`os.preadv`, numpy copies), so it runs in
threads of the training process: no worker processes, no shared-memory hand-over, no pickling. Every batch
is allocated whole (pinned for CUDA) and filled in place, with the values as stored (uint8 RGB pixels, int8 or
float16 tokens): the trainer decodes them on its device (`WindowIndex.decode`).

window mode: `workers` threads fill whole micro-batches; each window's frames are read by the kernel straight
  into its slot (one slice read per image-token / RGB-target array per window; a context frame is read again
  by each of the C windows that hold it).
episode mode: threads read whole episodes, one buffer of `shuffle_episodes` ahead (each frame read once per
  pass), and other threads cut the windows of the buffered episodes in the shuffled order, one copy per
  window and array."""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Callable, Iterable, Iterator

import torch

from training.data import LOW_DIM, WindowBatches, WindowIndex, read_episode
from training.order import DataOrder

Batch = dict[str, torch.Tensor]


def ordered_map(fn: Callable, items: Iterable, threads: int, ahead: int) -> Iterator:
    """`fn` over `items` in `threads` threads, at most `ahead` calls in flight, results in item order (with
    threads=0, in the caller). An exception in `fn` is raised at its item."""
    if threads == 0:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(threads, thread_name_prefix="loader") as pool:
        pending: deque = deque()
        try:
            for item in items:
                pending.append(pool.submit(fn, item))
                if len(pending) >= max(1, ahead):
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:  # the consumer stopped early: drop what has not started
            for future in pending:
                future.cancel()


def _chunks(windows, size: int) -> list:
    """Consecutive batches of `size` windows (the last one shorter if the length is not a multiple)."""
    return [windows[i:i + size] for i in range(0, len(windows), size)]


def micro_batches(order: DataOrder, epoch: int, start: int, workers: int = 0, pin: bool = False
                  ) -> Iterator[Batch]:
    """This rank's micro-batches of `epoch`, beginning with micro-batch number `start` of the epoch."""
    first = start * order.batch_size
    batches = WindowBatches(order.index, raw=True)
    if order.mode == "window":
        stream = order.window_stream(epoch)[first:]
        yield from ordered_map(partial(batches.fill, pin=pin), _chunks(stream, order.batch_size), workers,
                               2 * workers)
        return
    groups = []
    for eps, windows in order.episode_groups(epoch):
        if first >= len(windows):  # a whole buffer before the start position: never loaded
            first -= len(windows)
            continue
        groups.append((eps, windows[first:]))
        first = 0
    cuts = _episode_cuts(order.index, groups, order.batch_size, workers, order.shuffle_episodes)
    yield from ordered_map(lambda job: batches.cut(*job, pin=pin), cuts, workers, 2 * workers)


def _episode_cuts(index: WindowIndex, groups, batch_size: int, workers: int, buffer: int) -> Iterator:
    """(windows of one micro-batch, the buffered episodes they are cut from), in consumption order."""
    order = [int(e) for eps, _ in groups for e in eps]
    episodes = ordered_map(partial(read_episode, index), order, workers, buffer)  # one buffer ahead
    pending: list[int] = []
    buffers: dict[int, Batch] = {}
    for eps, windows in groups:
        # a micro-batch may span two buffers: the previous one is kept until its last window is cut
        buffers = {e: buffers[e] for e in {int(index.window_episode[w]) for w in pending}} | {
            int(e): next(episodes) for e in eps}
        for w in windows:
            pending.append(int(w))
            if len(pending) == batch_size:
                yield pending, buffers
                pending = []


def eval_batches(index: WindowIndex, batch_size: int, max_batches, workers: int = 0, pin: bool = False
                 ) -> Iterator[Batch]:
    """Val split windows in table order (the same batches at every evaluation)."""
    windows = index.windows("val")
    if max_batches is not None:
        windows = windows[:max_batches * batch_size]
    return ordered_map(partial(WindowBatches(index, raw=True).fill, pin=pin), _chunks(windows, batch_size), workers,
                       2 * workers)


def bytes_per_window(index: WindowIndex, mode: str) -> float:
    """Bytes per training window of the arrays as stored (before the RGB targets' codec, which stage one's
    writes and the reader's decompression handle), over the train split, in either mode."""
    frame = index.frame_bytes()
    eps = index.episodes_of("train")
    windows = float(index.windows_per_episode[eps].sum())
    if mode == "window":  # image tokens and targets per window, LOW_DIM arrays once per episode
        per_window = sum(frame[a] * n for a, _, _, n in index.reads if a not in LOW_DIM)
        return per_window + sum(frame[a] for a in LOW_DIM) * index.episodes["length"][eps].sum() / windows
    return sum(frame[a] * (hi - lo) for ep in eps
               for a, (lo, hi) in index.ranges(0, int(index.windows_per_episode[ep])).items()) / windows
