"""Benchmark: frames/s of the whole `worlddit cache` command against the bare encoder forward on the same
frames, batch, dtype and device (goal: ratio >= 0.9, i.e. reading, preprocessing and writing hidden behind the
encoder), and bytes per frame on disk. Ends with one `RESULT {json}` line."""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.build import CacheConfig, build_cache
from common.devices import resolve_device
from pipeline.encoders import load_image_encoder, resolve_dtype
from pipeline.libero_hdf5 import LiberoFile, find_task_files
from pipeline.preprocess import preprocess_frames
from pipeline.synthetic import make_raw_suite
from pipeline.tiny_encoders import save_tiny_encoders


def bare_encoder_fps(raw: Path, name: str, batch: int, device, dtype) -> tuple[float, int]:
    """Frames/s of the encoder alone: frames preprocessed beforehand, only forward passes timed."""
    encoder = load_image_encoder(name, random=True, device=device, dtype=dtype)
    frames = []
    for path in find_task_files(raw):
        f = LiberoFile(path)
        for key in f.demo_keys:
            d = f.load(key)
            frames += [preprocess_frames(d.agentview_rgb, "opengl"), preprocess_frames(d.eye_in_hand_rgb, "opengl")]
    images = torch.cat(frames)  # both cameras: 2 images per frame, as the cache encodes them
    encoder.encode(images[: 2 * batch])  # warm-up
    start = time.perf_counter()
    for i in range(0, len(images), 2 * batch):
        encoder.encode(images[i:i + 2 * batch])
    if device.type == "cuda":
        torch.cuda.synchronize()
    return len(images) / 2 / (time.perf_counter() - start), len(images) // 2


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--encoder", default="vit_base_patch16_224.mae")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--length", type=int, default=48)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--device", default="auto")
    p.add_argument("--dtype", default="auto")
    args = p.parse_args()
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    work = Path(tempfile.mkdtemp(prefix="bench_cache_"))
    try:
        raw = make_raw_suite(work / "raw", [[args.length] * args.episodes])
        text = save_tiny_encoders(work / "enc")["text"]
        bare_fps, frames = bare_encoder_fps(raw, args.encoder, args.batch_size, device, dtype)
        cfg = CacheConfig(raw_dir=raw, suite="bench", out=work / "cache", image_encoder=args.encoder,
                          text_encoder=str(text), random_weights=True, device=args.device, dtype=args.dtype,
                          batch_size=args.batch_size, episodes_per_shard=args.episodes)
        start = time.perf_counter()
        build_cache(cfg)
        whole = time.perf_counter() - start
        shard_bytes = sum(f.stat().st_size for f in (work / "cache" / "shards").rglob("*") if f.is_file())
        total_bytes = sum(f.stat().st_size for f in (work / "cache").rglob("*") if f.is_file())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    cache_fps = frames / whole
    result = {"encoder": args.encoder, "device": str(device), "dtype": str(dtype).removeprefix("torch."),
              "batch_size": args.batch_size, "frames": frames, "bare_encoder_frames_per_s": round(bare_fps, 2),
              "cache_command_frames_per_s": round(cache_fps, 2), "ratio": round(cache_fps / bare_fps, 3),
              "shard_bytes_per_frame": int(shard_bytes / frames), "cache_bytes_per_frame": int(total_bytes / frames)}
    rows = [("bare encoder forward", f"{bare_fps:8.2f} frames/s"), ("whole cache command", f"{cache_fps:8.2f} frames/s"),
            ("ratio (goal >= 0.9)", f"{cache_fps / bare_fps:8.3f}"),
            ("bytes per frame (shards)", f"{shard_bytes / frames:8.0f}")]
    print(f"\ncache build, {args.encoder}, {device} {result['dtype']}, batch {args.batch_size}, {frames} frames")
    for k, v in rows:
        print(f"  {k:<26} {v}")
    print("RESULT " + json.dumps(result))


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
