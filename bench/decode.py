"""Benchmark: frames/s of reading a LeRobot set (AV1 video, H.264 video, PNG in parquet: decode + parquet, both
cameras of a frame) against the bare image encoder's frames/s on the same machine (goal: AV1 decoding >= 3x the
encoder, so decoding never limits stage one), and the whole `worlddit cache` command's frames/s from each source
against its frames/s from the raw HDF5 of the same demos. 256x256 frames, as the regenerated and LeRobot sets
have. Ends with one `RESULT {json}` line."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from cache_build import BareEncoder
from common.devices import resolve_device
from pipeline.build import CacheConfig, build_cache
from pipeline.encoders import resolve_dtype
from pipeline.sources.lerobot import LeRobotSource
from pipeline.lerobot_write import LeRobotLayout, write_lerobot_dataset
from pipeline.sources import open_source
from pipeline.synthetic import synthetic_demo, write_task
from pipeline.tiny_encoders import save_tiny_encoders

LAYOUTS = {"lerobot v3.0 AV1": LeRobotLayout(codec="libsvtav1", crf=30),  # LeRobot's default encoding
           "lerobot v2.1 H.264": LeRobotLayout(version="v2.1", codec="libx264", crf=23),
           "lerobot v3.0 PNG": LeRobotLayout(frames="image")}


def read_fps(root: Path) -> tuple[float, int]:
    """Frames/s of loading every episode (frames of both cameras decoded, states and actions read)."""
    source = LeRobotSource(root)
    start, frames = time.perf_counter(), 0
    for ep in source.episodes():
        frames += len(source.load(ep))
    return frames / (time.perf_counter() - start), frames


def build_fps(src: Path, out: Path, args, text: Path) -> float:
    cfg = CacheConfig(raw_dir=src, suite="custom", out=out, image_encoder=args.encoder, text_encoder=str(text),
                      random_weights=True, device=args.device, dtype=args.dtype, batch_size=args.batch_size,
                      episodes_per_shard=args.episodes)
    start = time.perf_counter()
    build_cache(cfg)
    return args.episodes * args.length / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--encoder", default="vit_base_patch16_224.mae")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--length", type=int, default=32)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--device", default="auto")
    p.add_argument("--dtype", default="auto")
    p.add_argument("--no-build", action="store_true", help="Skip the cache builds (decode and encoder only).")
    args = p.parse_args()
    os.environ.setdefault("SVT_LOG", "1")
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    work = Path(tempfile.mkdtemp(prefix="bench_decode_"))
    try:
        raw, rng = work / "raw", np.random.default_rng(0)
        raw.mkdir()
        write_task(raw / "TASK_demo.hdf5", [synthetic_demo(rng, args.length, args.size) for _ in range(args.episodes)],
                   "do the task")
        text = save_tiny_encoders(work / "enc")["text"]
        hdf5 = open_source(raw)
        episodes = [(hdf5.tasks[ep.task_index].instruction, hdf5.load(ep), hdf5.image_convention(ep))
                    for ep in hdf5.episodes()]
        sets = {name: write_lerobot_dataset(work / name.replace(" ", "_"), episodes, layout)
                for name, layout in LAYOUTS.items()}
        encoder_fps = BareEncoder(raw, args.encoder, args.batch_size, device, dtype).fps()
        reading = {name: read_fps(root)[0] for name, root in sets.items()}
        builds = {} if args.no_build else {name: build_fps(src, work / f"cache_{i}", args, text)
                                           for i, (name, src) in enumerate({"libero hdf5": raw, **sets}.items())}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    rows = [(f"read {name}", fps, fps / encoder_fps) for name, fps in reading.items()]
    rows.append(("bare encoder forward", encoder_fps, 1.0))
    rows += [(f"cache build from {name}", fps, fps / builds["libero hdf5"]) for name, fps in builds.items()]
    print(f"\nLeRobot reading vs encoding, {args.encoder}, {device} {str(dtype).removeprefix('torch.')}, "
          f"{args.size}x{args.size}, {args.episodes} x {args.length} frames, {os.cpu_count()} CPUs")
    print(f"{'':36} {'frames/s':>10} {'ratio':>8}   (reads: to the encoder, goal AV1 >= 3; builds: to HDF5's)")
    for name, fps, ratio in rows:
        print(f"{name:36} {fps:10.2f} {ratio:8.2f}")
    result = {"encoder": args.encoder, "device": str(device), "size": args.size,
              "frames": args.episodes * args.length, "encoder_frames_per_s": round(encoder_fps, 2),
              "read_frames_per_s": {k: round(v, 1) for k, v in reading.items()},
              "read_to_encoder": {k: round(v / encoder_fps, 2) for k, v in reading.items()},
              "build_frames_per_s": {k: round(v, 2) for k, v in builds.items()},
              "build_to_hdf5": {k: round(v / builds["libero hdf5"], 3) for k, v in builds.items()}}
    print("RESULT " + json.dumps(result))


if __name__ == "__main__":
    main()
