"""Runs shard writes in this process or in `--workers` processes (each with its own encoder), with one
progress bar (frames/s, ETA) for all of them."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path

import torch

from cache_schemas import v1
from common.errors import UserError
from common.progress import progress
from pipeline import encoders as enc
from pipeline.plan import EpisodePlan
from pipeline.shard_writer import write_shard
from pipeline.sources import Source, source_of


def _write_all(cfg, out: Path, source: Source, shards: dict[int, list[EpisodePlan]], encoder, record: dict,
               on_frames) -> None:
    for shard, episodes in shards.items():
        write_shard(out, shard, episodes, source, encoder, cfg.batch_size, v1.dims_from_manifest(record), on_frames)


class CacheWorkerRefusal(UserError, RuntimeError):
    """A worker process refused its input (a bad file, a missing frame); its message, as the parent's."""


def _worker(cfg, out: Path, shards: dict, record: dict, threads: int, queue) -> None:
    torch.set_num_threads(threads)
    device = enc.resolve_device(cfg.device)
    encoder = enc.load_image_encoder(cfg.image_encoder, cfg.image_weights, cfg.random_weights, device,
                                     enc.resolve_dtype(cfg.dtype, device))
    if encoder.identity["checksum"] != record["encoders"]["image"]["checksum"]:
        raise enc.EncoderMismatchError("a worker loaded other image-encoder weights than the build records")
    try:
        _write_all(cfg, out, source_of(cfg), shards, encoder, record, queue.put)  # its own handles, like its encoder
    except UserError as e:  # the parent reports it as one line, as it would its own
        queue.put(str(e))
        raise SystemExit(1) from None


def run_shards(cfg, out: Path, source: Source, shards: dict[int, list[EpisodePlan]], encoder, record: dict,
               show_progress: bool = True) -> None:
    total = sum(ep.length for eps in shards.values() for ep in eps)
    bar = progress(total=total, unit="frame", desc="encoding", disable=not show_progress or total == 0, smoothing=0.1)
    try:
        workers = max(1, min(cfg.workers, len(shards)))
        if workers == 1:
            _write_all(cfg, out, source, shards, encoder, record, bar.update)
            return
        ctx = mp.get_context("spawn")  # fresh interpreters: no forked torch/HDF5 state
        queue = ctx.Queue()
        threads = max(1, torch.get_num_threads() // workers)
        ids = sorted(shards)
        procs = [ctx.Process(target=_worker, args=(cfg, out, {s: shards[s] for s in ids[w::workers]}, record,
                                                   threads, queue), daemon=True) for w in range(workers)]
        for p in procs:
            p.start()
        refusals = []
        while any(p.is_alive() for p in procs) or not queue.empty():
            try:
                item = queue.get(timeout=0.5)
            except Exception:  # queue.Empty: poll the processes again
                continue
            if isinstance(item, str):
                refusals.append(item)
            else:
                bar.update(item)
        if refusals:
            raise CacheWorkerRefusal(f"{refusals[0]} (complete shards are kept: fix the cause and run the same "
                                     f"command again)")
        failed = [p.exitcode for p in procs if p.exitcode != 0]
        if failed:
            raise RuntimeError(f"{len(failed)} cache worker(s) failed (exit codes {failed}); see their errors "
                               f"above. Complete shards are kept: fix the cause and run the same command again")
    finally:
        bar.close()
