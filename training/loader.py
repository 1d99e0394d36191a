"""Micro-batch iterators over a DataOrder, from any position of an epoch.

Loading is reads and copies, both of which release the GIL (`os.preadv`, zstd, numpy copies), so it runs in
threads of the training process: no worker processes, no shared-memory hand-over, no pickling. Batches hold the
values as stored (uint8 RGB pixels, int8 or float16 tokens): the trainer decodes them on its device
(`WindowIndex.decode`).

window mode: `workers` threads fill whole micro-batches (pinned for CUDA); each window's frames are read by the
  kernel straight into its slot (one slice read per image-token / RGB-target array per window; a context frame
  is read again by each of the C windows that hold it).
episode mode: each buffer of `shuffle_episodes` whole episodes is read once (`EpisodeFrames`, each frame read
  once per pass) on the training device, the next buffer while the current one is used, and the windows of the
  buffer are gathered from it in the shuffled order: by slice copies in `workers` threads on the CPU, by index
  on a GPU, so that on a GPU node the host only reads (each frame once) and the device forms the batches.
preloaded (`--preload host|device`): the train split's stored frames are read once (`EpisodeFrames` of every
  train episode), in host memory or the training device's; each micro-batch of either mode is gathered from
  them (no file I/O per step), the same windows in the same order as streaming, so the same weights. Every rank
  holds the whole train split: window mode's global permutation gives every rank windows of any episode, and
  episode mode deals the episodes anew each epoch, so a rank's share is not fixed."""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from typing import Iterator

import numpy as np
import torch

from common.distributed import Dist
from common.errors import UserError
from common.threads import ordered_map
from model.batch import RGB_TARGET, TEXT_EMBEDS
from training.data import LOW_DIM, TARGET_HALVES, WindowBatches, WindowIndex
from training.order import DataOrder

Batch = dict[str, torch.Tensor]
# `auto` preloads where the train split takes at most this share of the free memory: the rest is the
# network's and the optimizer's (device) or the page cache's and other processes' (host).
AUTO_DEVICE_SHARE = 0.5
AUTO_HOST_SHARE = 0.5


def _chunks(windows, size: int) -> list:
    """Consecutive batches of `size` windows (the last one shorter if the length is not a multiple)."""
    return [windows[i:i + size] for i in range(0, len(windows), size)]


def micro_batches(order: DataOrder, epoch: int, start: int, workers: int = 0, pin: bool = False,
                  preload: "EpisodeFrames | None" = None, device: torch.device | None = None) -> Iterator[Batch]:
    """This rank's micro-batches of `epoch`, beginning with micro-batch number `start` of the epoch (gathered
    from `preload` when given, else read from the caches; episode mode's buffers on `device`, the CPU if
    None)."""
    first = start * order.batch_size
    if order.mode == "episode":
        groups = _episode_groups_from(order, epoch, first)
        if preload is None:
            yield from _buffered_batches(order.index, groups, order.batch_size, workers, pin,
                                         device or torch.device("cpu"))
            return
        stream = np.concatenate([windows for _, windows in groups]) if groups else np.zeros(0, np.int64)
    else:
        stream = order.window_stream(epoch)[first:]
    fill = WindowBatches(order.index, raw=True).fill if preload is None else preload.gather
    yield from ordered_map(partial(fill, pin=pin), _chunks(stream, order.batch_size), workers, 2 * workers)


def _episode_groups_from(order: DataOrder, epoch: int, first: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Episode mode: the epoch's buffers from window position `first` on (whole buffers before it dropped)."""
    groups = []
    for eps, windows in order.episode_groups(epoch):
        if first >= len(windows):  # a whole buffer before the start position: never loaded
            first -= len(windows)
            continue
        groups.append((eps, windows[first:]))
        first = 0
    return groups


def _buffered_batches(index: WindowIndex, groups, batch_size: int, workers: int, pin: bool,
                      device: torch.device) -> Iterator[Batch]:
    """Episode mode from the caches: buffer g + 1 is read (in one background thread, its reads in `workers`
    threads) while the micro-batches of buffer g are gathered (in `workers` threads). A micro-batch that spans
    two buffers is gathered from both. The gathering jobs wait for their buffers themselves, so a batch ready
    is never held back by a read still running."""
    reader = ThreadPoolExecutor(1, thread_name_prefix="episode-buffer")
    load = partial(EpisodeFrames, index, device=device, workers=workers, recycle=True)

    def jobs() -> Iterator[list[tuple[Future, np.ndarray]]]:
        buffers = [reader.submit(load, groups[0][0])] if groups else []
        pending: list[tuple[Future, np.ndarray]] = []  # pieces of the next micro-batch, `filled` windows
        filled = 0
        for g, (_, windows) in enumerate(groups):
            if g + 1 < len(groups):  # one buffer ahead
                buffers.append(reader.submit(load, groups[g + 1][0]))
            buffer, buffers[g] = buffers[g], None  # held by the jobs that use it, and freed after them
            taken = 0
            while taken < len(windows):
                piece = windows[taken:taken + batch_size - filled]
                pending.append((buffer, piece))
                taken, filled = taken + len(piece), filled + len(piece)
                if filled == batch_size:
                    yield pending
                    pending, filled = [], 0
        if pending:
            yield pending

    def gather(pieces: list[tuple[Future, np.ndarray]]) -> Batch:
        parts = [buffer.result().gather(windows, pin) for buffer, windows in pieces]
        return parts[0] if len(parts) == 1 else {k: torch.cat([p[k] for p in parts]) for k in parts[0]}

    try:
        yield from ordered_map(gather, jobs(), workers, 2 * workers)
    finally:
        reader.shutdown(wait=True, cancel_futures=True)


class EpisodeFrames:
    """The stored frames of episode rows `episodes` of an index that their windows read, one tensor per array
    holding them back to back on `device` (host memory: the CPU), read once; `gather(windows)` forms a
    micro-batch of windows of those episodes, equal to `WindowBatches(raw=True).fill(windows)`: on the CPU by
    slice copies into a whole batch (pinned for CUDA), on a GPU by index on the GPU (`index_gather`). The store
    of `--preload` (every train episode) and episode mode's buffers (`shuffle_episodes` episodes)."""

    def __init__(self, index: WindowIndex, episodes: np.ndarray, device: torch.device, workers: int = 0,
                 recycle: bool = False):
        self.index, self.device = index, device
        self.fields = index.frame_fields()
        self.spans = _frame_spans(index, episodes)
        # array -> episode row -> the row of its frame 0 in this store (frame f of episode ep: base[ep] + f)
        self.base = {}
        for a, (lo, hi) in self.spans.items():
            self.base[a] = np.zeros(len(index.episodes["length"]), np.int64)
            self.base[a][episodes] = np.concatenate([[0], np.cumsum(hi - lo)[:-1]]) - lo
        self.store = self._read(episodes, workers, recycle)
        self.batches = WindowBatches(index, raw=True)
        self.host = {a: t.numpy() for a, t in self.store.items()} if device.type == "cpu" else None
        # the text embedding of each episode of the store (index_gather's), row ep of the index at text_row[ep]
        self.text_row = np.zeros(len(index.episodes["length"]), np.int64)
        self.text_row[episodes] = np.arange(len(episodes))
        self.text = torch.from_numpy(np.stack([index.text_embeds(int(e)) for e in episodes])).to(device)

    def _read(self, eps: np.ndarray, workers: int, recycle: bool) -> dict[str, torch.Tensor]:
        """Every array of episodes `eps`, back to back, on the store's device: one (array, episode) read per job
        in `workers` threads, all arrays in one pool (per-array pools leave threads idle at each array's end).
        An array is moved to the device once its last episode is read, so a device store holds at most the
        arrays in flight in host memory, never its frames twice. With `recycle` a CPU store takes the index's
        recycled memory (the buffers that episode mode reads again and again); a device store's host copies
        are transient and are not kept in that pool."""
        hosts: dict[str, torch.Tensor] = {}
        lock = threading.Lock()

        def host(a: str) -> np.ndarray:
            with lock:
                if a not in hosts:
                    shape, dtype = self.fields[a]
                    lo, hi = self.spans[a]
                    frames = (int((hi - lo).sum()), *shape)
                    pooled = recycle and self.device.type == "cpu"
                    hosts[a] = self.index.memory.empty(frames, dtype) if pooled else torch.empty(frames, dtype=dtype)
                return hosts[a].numpy()

        def load(job: tuple[str, int]) -> tuple[str, int]:
            a, i = job
            lo, hi = (int(x[i]) for x in self.spans[a])
            row = int(self.base[a][eps[i]])
            self.index.read(int(eps[i]), a, lo, hi, out=host(a)[row + lo:row + hi])
            return job

        store = {}
        jobs = [(a, i) for a in self.fields for i in range(len(eps))]
        for a, i in ordered_map(load, jobs, workers, 2 * workers):  # in order: array a is complete at its last
            if i == len(eps) - 1:
                with lock:
                    store[a] = hosts.pop(a).to(self.device)
        return store

    @staticmethod
    def nbytes(index: WindowIndex, episodes: np.ndarray) -> int:
        """Bytes the stored frames of `episodes` take in memory."""
        frame = index.frame_bytes()
        return sum(frame[a] * int((hi - lo).sum()) for a, (lo, hi) in _frame_spans(index, episodes).items())

    def gather(self, windows, pin: bool = False) -> Batch:
        """The micro-batch of window ids `windows`, as stored, on this store's device (pinned when asked and
        on the CPU, so that its copy to the GPU is asynchronous)."""
        if self.host is not None:
            return self.batches.take(windows, self.host, self.base, pin)
        return self.index_gather(windows)

    def index_gather(self, windows) -> Batch:
        """`gather` by index on the store's device: a few indexing kernels per batch, no copy per window."""
        index, b = self.index, len(windows)
        ep = index.window_episode[windows]
        u = torch.from_numpy(index.window_start[windows]).to(self.device)[:, None]
        batch, targets = {}, [None, None]
        for r in index.reads:
            shape, _ = self.fields[r.array]
            base = torch.from_numpy(self.base[r.array][ep]).to(self.device)[:, None]
            # frames before a start-padded window's episode are its first frame (Geometry.clamp)
            rows = (base + (u + r.offset + torch.arange(r.count, device=self.device)).clamp_min(0)).reshape(-1)
            x = self.store[r.array].index_select(0, rows).reshape(b, r.count, *shape)
            if r.key in TARGET_HALVES:
                targets[TARGET_HALVES[r.key]] = x[:, 0]
            else:
                batch[r.key] = x
        batch[RGB_TARGET] = torch.cat(targets, dim=1)
        batch[TEXT_EMBEDS] = self.text[torch.from_numpy(self.text_row[ep]).to(self.device)]
        return batch


def _frame_spans(index: WindowIndex, episodes: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Array -> (first, stop) per episode of `episodes`: the frames that the episode's windows read."""
    first, n = index.geometry.first_start, index.windows_per_episode[episodes]
    return {a: (np.full(len(n), max(0, lo), np.int64), np.asarray(hi, np.int64))
            for a, (lo, hi) in index.ranges(first, first + n).items()}


def host_available() -> int:
    """Bytes of host memory a new allocation can take: the kernel's MemAvailable (free pages plus the page
    cache it can drop: a node that has just built or read the cache holds it there), else the free pages."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def preloaded(mode: str, order: DataOrder, device: torch.device, workers: int, log=print) -> EpisodeFrames | None:
    """The `--preload` store for `mode` (none, host, device, or auto: device where the split fits
    AUTO_DEVICE_SHARE of the GPU's free memory, else host where one copy per rank on this host (torchrun's
    LOCAL_WORLD_SIZE) fits AUTO_HOST_SHARE of its available memory, else none), or None for none. Says what
    it chose and its size; an explicit host or device that cannot hold the split is refused in one line."""
    if mode == "none":
        return None
    need = EpisodeFrames.nbytes(order.index, order.episodes)
    local_world = Dist.from_env().local_world
    host_free = host_available()
    gpu_free = torch.cuda.mem_get_info(device)[0] if device.type == "cuda" else None
    if mode == "auto":
        if gpu_free is not None and need < AUTO_DEVICE_SHARE * gpu_free:
            mode = "device"
        elif need * local_world < AUTO_HOST_SHARE * host_free:
            mode = "host"
        else:
            mode = "none"
        log(f"[train] preload auto: {mode} (train split {need / 1e9:.2f} GB as stored, x{local_world} ranks "
            f"on this host; {host_free / 1e9:.1f} GB host memory available"
            f"{f', {gpu_free / 1e9:.1f} GB free on the GPU' if gpu_free is not None else ''})")
        if mode == "none":
            return None
    on_gpu = mode == "device" and gpu_free is not None
    if on_gpu and need > gpu_free:
        raise UserError(f"--preload device: the train split takes {need / 1e9:.2f} GB as stored and the GPU has "
                        f"{gpu_free / 1e9:.2f} GB free; use --preload host or none")
    if not on_gpu and need * local_world > host_free:
        raise UserError(f"--preload {mode}: the train split takes {need / 1e9:.2f} GB as stored, x{local_world} "
                        f"ranks on this host, and {host_free / 1e9:.2f} GB of host memory is available; use "
                        f"--preload none (streaming)")
    start = time.perf_counter()
    store = EpisodeFrames(order.index, order.episodes, device if on_gpu else torch.device("cpu"), workers)
    log(f"[train] preload {mode}: train split {need / 1e9:.2f} GB read into {'GPU' if on_gpu else 'host'} "
        f"memory in {time.perf_counter() - start:.1f} s (every rank holds its own copy)")
    return store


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
        per_window = sum(frame[r.array] * r.count for r in index.reads if r.array not in LOW_DIM)
        return per_window + sum(frame[a] for a in LOW_DIM) * index.episodes["length"][eps].sum() / windows
    return EpisodeFrames.nbytes(index, eps) / windows
