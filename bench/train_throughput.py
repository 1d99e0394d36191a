"""Benchmark of stage two. (1) Training samples/s of the `paper` network fed from the cache against online
encoding (the frozen MAE ViT-B/16, random weights, run on the raw frames inside each step, as Seer trains), same
batch and device, as a ratio beside the ratio FLOP counts predict. (2) Loader-only windows/s in both shuffle modes,
as bytes/s against the raw read bandwidth of the cache's shard files at the same parallelism (goal >= 80%), in
the steady state and in the first epoch (which also verifies every frame's checksum), gathered from the train
split preloaded in host memory (`--preload host`), and episode mode's buffer reads alone (all the host does in
episode mode on a GPU, which gathers the windows itself); beside them, the windows/s one GPU's step consumes at
the paper preset (its FLOP per sample at a given share of a GPU's bf16 peak). Ends with `RESULT {json}`.

The bench cache is written by stage one with a 0-block ViT of ViT-B/16's token layout and width (its tokens cost
a patch embedding): loading and training speed depend on token shapes, not values. Its text encoder is the tiny
test one (E = 32 instead of 512: one Linear of the network is narrower)."""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from timm.models import build_model_with_cfg, generate_default_cfgs, register_model
from timm.models.vision_transformer import VisionTransformer
from torch.utils.flop_counter import FlopCounterMode

from pipeline.build import CacheConfig, build_cache
from pipeline.encoders import IMAGE_ENCODER_DEFAULT, load_image_encoder
from pipeline.sources.libero_hdf5 import LiberoFile
from pipeline.preprocess import preprocess_frames, rgb_targets
from pipeline.synthetic import make_raw_suite
from pipeline.tiny_encoders import save_tiny_encoders
from training import TrainConfig, Trainer
from training.data import WindowIndex, open_caches
from training.loader import EpisodeFrames, bytes_per_window, micro_batches
from training.order import DataOrder

BENCH_VIT = "vit_embed768_patch16_224"
ONLINE_VIT = IMAGE_ENCODER_DEFAULT  # the frozen encoder online encoding runs (random weights)
MODES = ("window", "episode")
generate_default_cfgs({BENCH_VIT: {"num_classes": 0, "input_size": (3, 224, 224)}})


@register_model
def vit_embed768_patch16_224(pretrained: bool = False, **kwargs) -> VisionTransformer:
    return build_model_with_cfg(VisionTransformer, BENCH_VIT, pretrained,
                                **{**dict(patch_size=16, embed_dim=768, depth=0, num_heads=12, num_classes=0),
                                   **kwargs})


def make_cache(work: Path, episodes: int, length: int) -> Path:
    raw = make_raw_suite(work / "raw", [[length] * episodes])
    text = save_tiny_encoders(work / "enc")["text"]
    return build_cache(CacheConfig(raw_dir=raw, suite="bench", out=work / "cache", image_encoder=BENCH_VIT,
                                   text_encoder=str(text), random_weights=True, device="cpu", dtype="float32",
                                   batch_size=64, episodes_per_shard=episodes, val_fraction=0.0))


class OnlineBatches:
    """The cache's batches with the image tokens and RGB targets recomputed from raw frames in each step."""

    def __init__(self, trainer: Trainer, raw: Path, device: torch.device, dtype: torch.dtype,
                 encoder: str = ONLINE_VIT):
        self.cache, self.index, self.trainer = trainer.caches[0], trainer.index, trainer
        self.encoder = load_image_encoder(encoder, random=True, device=device, dtype=dtype)
        e = self.cache.episodes
        self.raw = {}
        for ep, (f, key) in enumerate(zip(e["source_file"], e["demo_key"])):
            file = LiberoFile(raw / str(f))
            demo = file.load(str(key))
            self.raw[ep] = (file.image_convention, demo.agentview_rgb, demo.eye_in_hand_rgb)
        self.batches = micro_batches(trainer.order, 0, 0)

    def images(self, windows: np.ndarray, frames: slice) -> tuple[torch.Tensor, torch.Tensor]:
        """Preprocessed (N, 3, 224, 224) images of both cameras at `frames` relative to each window start."""
        out = []
        for cam in (1, 2):
            per = []
            for w in windows:
                episode, start = self.raw[int(self.index.window_episode[w])], self.index.window_start[w]
                per.append(preprocess_frames(episode[cam][start + frames.start:start + frames.stop], episode[0]))
            out.append(torch.cat(per))
        return out[0], out[1]

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        batch = next(self.batches)  # low-dimensional arrays and text; the token and target fields are replaced
        b, c, h = len(batch["actions"]), self.trainer.cfg.network.context_steps, self.trainer.cfg.network.horizon
        windows = np.random.default_rng(0).choice(len(self.index.window_start), b)
        primary, wrist = self.images(windows, slice(0, c))
        tokens = self.encoder.encode(torch.cat([primary, wrist]).to(self.encoder.device)).to(torch.float16)
        batch["primary_tokens"], batch["wrist_tokens"] = tokens.unflatten(0, (2, b, c)).unbind(0)
        target_p, target_w = self.images(windows, slice(c + h - 1, c + h))
        batch["rgb_target"] = torch.cat([rgb_targets(target_p), rgb_targets(target_w)], 1).to(torch.float16)
        return batch


def step_times(trainer: Trainer, feeds: dict, steps: int) -> dict[str, float]:
    """Median seconds per training step of each feed, steps interleaved (A B A B ...) so that a shared
    machine's load shifts hit both alike; one warm-up step each."""
    sync = torch.cuda.synchronize if trainer.device.type == "cuda" else (lambda: None)
    times = {name: [] for name in feeds}
    for i in range(steps + 1):
        for name, batches in feeds.items():
            sync()
            start = time.perf_counter()
            trainer.train_step(batches)
            sync()
            if i:
                times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) for name, t in times.items()}


def flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def windows_per_s(order: DataOrder, epoch: int, workers: int, device: torch.device, preload=None) -> float:
    """Windows/s of one epoch's micro-batches of `order`, nothing else done, as the trainer on `device` asks
    for them (on a GPU: window mode's batches pinned, episode mode's buffers on the GPU, gathered there)."""
    cuda = device.type == "cuda"
    start, n = time.perf_counter(), 0
    for batch in micro_batches(order, epoch, 0, workers, pin=cuda, preload=preload, device=device):
        n += len(batch["actions"])
    if cuda:
        torch.cuda.synchronize(device)
    return n / (time.perf_counter() - start)


def buffer_read_rate(order: DataOrder, workers: int) -> float:
    """Windows/s of reading episode mode's epoch-1 buffers alone, one after another (`EpisodeFrames`): the
    host's whole share of episode mode on a GPU, where the windows are gathered on the device."""
    groups = order.episode_groups(1)
    start = time.perf_counter()
    for eps, _ in groups:
        EpisodeFrames(order.index, eps, torch.device("cpu"), workers, recycle=True)
    return sum(len(w) for _, w in groups) / (time.perf_counter() - start)


def raw_read_rate(cache_dir: Path, readers: int, repeats: int = 3) -> float:
    """Bytes/s of plainly reading every shard file `repeats` times (page cache warm, as for the loader) with `readers`
    threads in parallel, one per loader worker, so that the loader is compared with reading at its own
    parallelism. Each thread reads into one reused buffer, which stays in the CPU's cache where the loader's
    batches do not: an optimistic baseline."""
    files = [p for p in (cache_dir / "shards").rglob("*") if p.is_file() and p.name != "zarr.json"] * repeats
    size = max(p.stat().st_size for p in files)

    def read(part: list[Path]) -> int:
        buf, total = bytearray(size), 0
        for p in part:
            with open(p, "rb", buffering=0) as f:
                total += f.readinto(buf)
        return total

    readers = max(1, readers)
    start = time.perf_counter()
    with ThreadPoolExecutor(readers) as pool:
        total = sum(pool.map(read, [files[i::readers] for i in range(readers)]))
    return total / (time.perf_counter() - start)


def step_gflop_per_sample(trainer: Trainer, batch_size: int) -> float:
    """FLOP of one training step (forward + backward) per sample of the trainer's network."""
    batch = trainer._to_device(next(micro_batches(trainer.order, 0, 0)))
    total = flops(lambda: trainer.policy.compute_loss(batch)["loss"].backward())
    trainer.optimizer.zero_grad(set_to_none=True)
    return total / batch_size / 1e9


def training_rates(trainer: Trainer, raw: Path, args, encoder: str = ONLINE_VIT) -> dict:
    """Samples/s from the cache and with online encoding by `encoder`, and what FLOP counts predict for their
    ratio."""
    dtype = torch.bfloat16 if trainer.bf16 else torch.float32
    online = OnlineBatches(trainer, raw, trainer.device, dtype, encoder)
    feeds = {"cache": micro_batches(trainer.order, 0, 0, args.workers, trainer.device.type == "cuda"),
             "online": online}
    seconds = step_times(trainer, feeds, args.steps)
    cache_sps, online_sps = args.batch_size / seconds["cache"], args.batch_size / seconds["online"]
    batch = trainer._to_device(next(micro_batches(trainer.order, 0, 0)))
    step_flops = flops(lambda: trainer.policy.compute_loss(batch)["loss"].backward())
    trainer.optimizer.zero_grad(set_to_none=True)
    images = torch.zeros(2 * trainer.cfg.network.context_steps * args.batch_size, 3, 224, 224, device=trainer.device)
    encode_flops = flops(lambda: online.encoder.encode(images))
    return {"cache_samples_per_s": round(cache_sps, 3), "online_samples_per_s": round(online_sps, 3),
            "speedup": round(cache_sps / online_sps, 3),
            "flop_speedup": round((step_flops + encode_flops) / step_flops, 3),
            "train_gflop_per_sample": round(step_flops / args.batch_size / 1e9, 2),
            "encode_gflop_per_sample": round(encode_flops / args.batch_size / 1e9, 2)}


def _range(values: np.ndarray, digits: int) -> list[float]:
    """[min, max] of one measurement's rounds, rounded: printed beside its median."""
    return [round(float(values.min()), digits), round(float(values.max()), digits)]


def loader_rates(trainer: Trainer, cache_dir: Path, args) -> dict:
    """Loader-only windows/s of both modes against the raw read of the shard files at the same parallelism.
    Each mode's first epoch runs on a fresh reader of the cache (so it verifies every checksum); then `rounds`
    rounds of the raw read, both modes' epoch 1 and episode mode's buffer reads, interleaved so that a
    shared machine's load shifts hit all alike; each share of raw is the median of its per-round ratios."""
    geometry, b, w, device = trainer.index.geometry, args.loader_batch_size, args.workers, trainer.device
    orders = {m: DataOrder(WindowIndex(open_caches([cache_dir]), geometry), m, batch_size=b, grad_accum=1,
                           seed=0, shuffle_episodes=4) for m in MODES}
    first = {m: windows_per_s(orders[m], 0, w, device) for m in MODES}  # checksums, recycled memory warmed up
    runs: dict[str, list[float]] = {k: [] for k in ("raw", *MODES, "buffers")}
    for _ in range(args.rounds):
        runs["raw"].append(raw_read_rate(cache_dir, w))
        for m in MODES:
            runs[m].append(windows_per_s(orders[m], 1, w, device))
        runs["buffers"].append(buffer_read_rate(orders["episode"], w))
    raw = np.array(runs["raw"])
    bpw = {m: bytes_per_window(trainer.index, m) for m in MODES}
    out = {"raw_read_mb_per_s": round(float(np.median(raw)) / 1e6, 1),
           "raw_read_mb_per_s_range": _range(raw / 1e6, 0),
           "loader_workers": w, "loader_batch_size": b, "rounds": args.rounds}
    for m in MODES:
        wps = float(np.median(runs[m]))
        start = time.perf_counter()
        store = EpisodeFrames(orders[m].index, orders[m].episodes, torch.device("cpu"), w)
        load_s = time.perf_counter() - start
        pre = windows_per_s(orders[m], 1, w, device, store)
        shares = np.array(runs[m]) * bpw[m] / raw
        out |= {f"{m}_windows_per_s": round(wps, 1), f"{m}_bytes_per_window": int(bpw[m]),
                f"{m}_preloaded_windows_per_s": round(pre, 1), f"{m}_preloaded_over_streaming": round(pre / wps, 2),
                f"{m}_preload_seconds": round(load_s, 2), f"{m}_mb_per_s": round(wps * bpw[m] / 1e6, 1),
                f"{m}_of_raw_read": round(float(np.median(shares)), 3),
                f"{m}_of_raw_read_range": _range(shares, 3),
                f"{m}_first_epoch_windows_per_s": round(first[m], 1),
                f"{m}_first_epoch_of_raw_read": round(first[m] * bpw[m] / float(np.median(raw)), 3)}
    shares = np.array(runs["buffers"]) * bpw["episode"] / raw
    out |= {"episode_buffer_reads_windows_per_s": round(float(np.median(runs["buffers"])), 1),
            "episode_buffer_reads_of_raw_read": round(float(np.median(shares)), 3),
            "episode_buffer_reads_of_raw_read_range": _range(shares, 3)}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--batch-size", type=int, default=2, help="training micro-batch (paper network)")
    p.add_argument("--loader-batch-size", type=int, default=40, help="loader micro-batch (the paper's per GPU)")
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--length", type=int, default=60)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the loader measurements")
    p.add_argument("--device", default="auto")
    p.add_argument("--part", choices=("all", "training", "loader"), default="all")
    p.add_argument("--gpu-tflops", type=float, default=989.0, help="a GPU's dense bf16 peak (H100 SXM: 989)")
    p.add_argument("--mfu", type=float, default=0.4, help="the share of that peak a training step reaches")
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_train_"))
    try:
        cache_dir = make_cache(work, args.episodes, args.length)
        cfg = TrainConfig.preset("paper", caches=[cache_dir], out=work / "run", batch_size=args.batch_size,
                                 grad_accum=1, global_batch=args.batch_size, workers=args.workers,
                                 device=args.device, shuffle_episodes=4)
        trainer = Trainer(cfg)
        result = {"device": str(trainer.device) + (f" ({torch.cuda.get_device_name()})"
                                                   if trainer.device.type == "cuda" else ""),
                  "bf16": trainer.bf16, "batch_size": args.batch_size, "steps": args.steps}
        if args.part in ("all", "training"):
            result |= training_rates(trainer, work / "raw", args)
        if args.part in ("all", "loader"):
            result |= loader_rates(trainer, cache_dir, args)
            gflop = result.get("train_gflop_per_sample") or step_gflop_per_sample(trainer, args.batch_size)
            result["paper_windows_per_s_per_gpu"] = round(args.mfu * args.gpu_tflops * 1e3 / gflop, 1)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    r = result
    print(f"\ntraining throughput, paper network, {r['device']}, batch {args.batch_size}, bf16 {r['bf16']}")
    rows = []
    if "speedup" in r:
        rows += [("from the cache", f"{r['cache_samples_per_s']:10.3f} samples/s"),
                 ("online MAE encoding", f"{r['online_samples_per_s']:10.3f} samples/s"),
                 ("speedup (measured)", f"{r['speedup']:10.3f} x"),
                 ("speedup (FLOP counts)", f"{r['flop_speedup']:10.3f} x")]
    if "raw_read_mb_per_s" in r:
        lo, hi = r["raw_read_mb_per_s_range"]
        rows += [(f"raw shard read, {args.workers} readers", f"{r['raw_read_mb_per_s']:10.1f} MB/s (median of "
                  f"{r['rounds']} rounds, {lo:.0f}..{hi:.0f})")]
        for m in MODES:
            rows += [(f"loader, {m} mode", f"{r[f'{m}_windows_per_s']:10.1f} windows/s  "
                      f"{r[f'{m}_bytes_per_window'] / 1e6:6.3f} MB/window  {r[f'{m}_mb_per_s']:8.1f} MB/s = "
                      f"{r[f'{m}_of_raw_read']:6.1%} of raw (goal 80%; rounds "
                      f"{r[f'{m}_of_raw_read_range'][0]:.0%}..{r[f'{m}_of_raw_read_range'][1]:.0%})"),
                     ("  first epoch (checksums)", f"{r[f'{m}_first_epoch_windows_per_s']:10.1f} windows/s  "
                      f"= {r[f'{m}_first_epoch_of_raw_read']:6.1%} of raw"),
                     ("  preloaded (host)", f"{r[f'{m}_preloaded_windows_per_s']:10.1f} windows/s  "
                      f"= {r[f'{m}_preloaded_over_streaming']:.2f}x streaming "
                      f"(loaded in {r[f'{m}_preload_seconds']} s)")]
        rows += [("  buffer reads alone", f"{r['episode_buffer_reads_windows_per_s']:10.1f} windows/s  "
                  f"= {r['episode_buffer_reads_of_raw_read']:6.1%} of raw (the host's share on a GPU; rounds "
                  f"{r['episode_buffer_reads_of_raw_read_range'][0]:.0%}.."
                  f"{r['episode_buffer_reads_of_raw_read_range'][1]:.0%})")]
        need = r.get("paper_windows_per_s_per_gpu")
        if need:
            rows += [("paper step consumes", f"{need:10.1f} windows/s per GPU at {args.mfu:.0%} of "
                      f"{args.gpu_tflops:g} TFLOP/s ({r['window_bytes_per_window'] * need / 1e9:.2f} GB/s window "
                      f"mode, {r['episode_bytes_per_window'] * need / 1e9:.2f} GB/s episode mode)")]
    for k, v in rows:
        print(f"  {k:<26} {v}")
    print("RESULT " + json.dumps(result))


if __name__ == "__main__":
    main()
