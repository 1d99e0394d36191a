"""Benchmark: frames/s of the `worlddit cache` command against the bare encoder forward on the same frames,
batch, dtype and device, the encoder timed before and after the command (their mean; a gap between the two
shows a load shift on a shared machine). Goal: steady-state ratio >= 0.9, i.e. reading, preprocessing and
writing hidden behind the encoder. The command's start-up (planning, loading the encoders, the first batch)
is timed apart from its steady state (first encoder batch done to last); what the CPU side sustains per core
(preprocessing and RGB-target pixels, and writing, each timed where it runs; reading the HDF5 files is not
included); and bytes per frame on disk. Ends with `RESULT {json}`."""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import zarr

import pipeline.shard_writer as shard_writer
from common.devices import resolve_device
from pipeline.build import CacheConfig, build_cache
from pipeline.encoders import load_image_encoder, resolve_dtype
from pipeline.sources.libero_hdf5 import LiberoFile, find_task_files
from pipeline.preprocess import preprocess_frames
from pipeline.synthetic import make_raw_suite
from pipeline.tiny_encoders import save_tiny_encoders


class BareEncoder:
    """The encoder alone on the suite's frames, preprocessed beforehand: `fps()` times only forward passes."""

    def __init__(self, raw: Path, name: str, batch: int, device, dtype):
        self.encoder = load_image_encoder(name, random=True, device=device, dtype=dtype)
        frames = []
        for path in find_task_files(raw):
            f = LiberoFile(path)
            for key in f.demo_keys:
                d = f.load(key)
                frames += [preprocess_frames(d.agentview_rgb, "opengl"),
                           preprocess_frames(d.eye_in_hand_rgb, "opengl")]
        self.images = torch.cat(frames)  # both cameras: 2 images per frame, as the cache encodes them
        self.frames, self.batch, self.device = len(self.images) // 2, batch, device
        self.encoder.encode(self.images[: 2 * batch])  # warm-up

    def fps(self) -> float:
        start = time.perf_counter()
        for i in range(0, len(self.images), 2 * self.batch):
            self.encoder.encode(self.images[i:i + 2 * self.batch])
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        return self.frames / (time.perf_counter() - start)


class Timed:
    """Wraps `owner.name` to add up the seconds spent in it (over all threads) and when it last returned."""

    def __init__(self, owner, name: str):
        self.owner, self.name, self.original = owner, name, getattr(owner, name)
        self.seconds, self.calls, self.returns = 0.0, 0, []

        def timed(*a, **k):
            start = time.perf_counter()
            out = self.original(*a, **k)
            self.seconds += time.perf_counter() - start
            self.calls += 1
            self.returns.append(time.perf_counter())
            return out
        setattr(owner, name, timed)

    def restore(self) -> None:
        setattr(self.owner, self.name, self.original)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--encoder", default="vit_base_patch16_224.mae")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--length", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--device", default="auto")
    p.add_argument("--dtype", default="auto")
    p.add_argument("--token-dtype", default="float16")
    args = p.parse_args(argv)
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    work = Path(tempfile.mkdtemp(prefix="bench_cache_"))
    try:
        raw = make_raw_suite(work / "raw", [[args.length] * args.episodes])
        text = save_tiny_encoders(work / "enc")["text"]
        bare = BareEncoder(raw, args.encoder, args.batch_size, device, dtype)
        frames, bare_before = bare.frames, bare.fps()
        cfg = CacheConfig(raw_dir=raw, suite="custom", out=work / "cache", image_encoder=args.encoder,
                          text_encoder=str(text), random_weights=True, device=args.device, dtype=args.dtype,
                          batch_size=args.batch_size, episodes_per_shard=args.episodes, token_dtype=args.token_dtype)
        batches = Timed(shard_writer, "_stored_tokens")  # called once per encoder batch, right after it
        prepare = Timed(shard_writer, "_prepare")  # reading the raw frames is in _segments, before: see below
        writes = Timed(zarr.Array, "__setitem__")
        start = time.perf_counter()
        try:
            build_cache(cfg)
        finally:
            for t in (batches, prepare, writes):
                t.restore()
        whole = time.perf_counter() - start
        bare_after = bare.fps()  # the encoder timed before and after the command: a load shift shows as a gap
        bare_fps = (bare_before + bare_after) / 2
        shard_bytes = sum(f.stat().st_size for f in (work / "cache" / "shards").rglob("*") if f.is_file())
        total_bytes = sum(f.stat().st_size for f in (work / "cache").rglob("*") if f.is_file())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    first, last = batches.returns[0], batches.returns[-1]
    steady_frames = frames - min(args.batch_size, frames)
    steady_fps = steady_frames / (last - first) if steady_frames else float("nan")
    startup = first - start - min(args.batch_size, frames) / steady_fps  # the first batch at the steady pace
    result = {"encoder": args.encoder, "device": str(device), "dtype": str(dtype).removeprefix("torch."),
              "token_dtype": args.token_dtype, "batch_size": args.batch_size, "frames": frames,
              "bare_encoder_frames_per_s": round(bare_fps, 2),
              "bare_encoder_before_after": [round(bare_before, 2), round(bare_after, 2)],
              "startup_s": round(startup, 2),
              "steady_frames_per_s": round(steady_fps, 2), "steady_ratio": round(steady_fps / bare_fps, 3),
              "whole_command_frames_per_s": round(frames / whole, 2),
              "whole_ratio": round(frames / whole / bare_fps, 3),
              "prepare_frames_per_s_per_core": round(frames / prepare.seconds, 1),
              "write_frames_per_s_per_core": round(frames / writes.seconds, 1),
              "shard_bytes_per_frame": int(shard_bytes / frames), "cache_bytes_per_frame": int(total_bytes / frames)}
    r = result
    rows = [("bare encoder forward", f"{bare_fps:8.2f} frames/s (mean of {bare_before:.2f} before and "
                                     f"{bare_after:.2f} after the command)"),
            ("command start-up", f"{r['startup_s']:8.2f} s (plan, encoders; first batch's excess over steady)"),
            ("command steady state", f"{steady_fps:8.2f} frames/s"),
            ("steady ratio (goal >= 0.9)", f"{r['steady_ratio']:8.3f}"),
            ("whole command", f"{r['whole_command_frames_per_s']:8.2f} frames/s (ratio {r['whole_ratio']:.3f})"),
            ("CPU: preprocess + targets",
             f"{r['prepare_frames_per_s_per_core']:8.1f} frames/s per core (both cameras)"),
            ("CPU: writes (zstd, crc32c)", f"{r['write_frames_per_s_per_core']:8.1f} frames/s per core"),
            ("bytes per frame (shards)", f"{shard_bytes / frames:8.0f}")]
    print(f"\ncache build, {args.encoder}, {device} {result['dtype']}, tokens {args.token_dtype}, batch "
          f"{args.batch_size}, {frames} frames")
    for k, v in rows:
        print(f"  {k:<28} {v}")
    print("RESULT " + json.dumps(result))
    return result


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
