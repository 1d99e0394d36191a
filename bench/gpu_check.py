"""The first GPU numbers in one command: every stage smoke-tested through the real CLI on CUDA, and each
benchmark against its baseline in the same run, in under 8 minutes on one H100 (docs/GPU_RESULTS.md).

    python bench/gpu_check.py [--out FILE] [--parts a,b,...] [--budget SECONDS]
    python bench/gpu_check.py --cpu     # the same parts at tiny sizes on a CPU (tests/test_gpu_check.py)

Parts, in this order (`--parts` runs a selection, with the parts it needs):
  smoke_cache       `worlddit cache` of a small LIBERO-format file, random ViT-B/16 in bf16, checksums verified
  smoke_train       `worlddit train --preset paper`, a few dozen steps
  smoke_torchrun    the same under `torchrun --nproc-per-node 1`, and a DDP step over NCCL (a world of one
                    never opens a process group in the trainer, so the backend is checked on its own)
  smoke_eval        one short `worlddit eval` episode (MuJoCo on EGL)
  bench_training    paper-preset samples/s from the cache against online ViT-B/16 encoding, and MFU
  bench_loader      loader windows/s in both shuffle modes and preloaded, against the raw read and the step
  bench_stall       step time while episode buffers are read (and copied to the GPU) in the background,
                    against none; also through pinned staging on a side stream
  bench_cache_build the cache build's steady frames/s against the bare encoder
  bench_sampler     action-chunk latency, context-cached against full recompute, batch 1 and 16
  bench_sim         simulator steps/s rendering on EGL (the renderer named) against physics alone
  smoke_compile     `worlddit train --compile` against the eager run's samples/s (last: the longest)

Each part prints one line `RESULT {json}` (ok, status, seconds, its numbers, a one-line summary) and runs
under a cap; a part past its cap or the global budget ends as `timeout` / `skipped`, a part that fails
prints its error, and the next part runs. After every part the markdown rows for docs/GPU_RESULTS.md are
rewritten to --out (default $OUT/gpu_check.md, else /tmp/gpu_check.md), the RESULT lines to the .jsonl beside
it and each command's log to the _logs folder beside it, so a run cut short keeps what it measured. Exit
status 1 when a part failed or timed out. No downloads: every encoder has random weights.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import partial
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout; the sibling benches import as modules (bench/ is on the path)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from cache_build import main as cache_build_bench  # noqa: E402
from sampler import DTYPES, chunk_latency, make_obs  # noqa: E402
from train_throughput import BENCH_VIT, loader_rates, make_cache, training_rates  # noqa: E402

from model.config import WorldDiTConfig  # noqa: E402
from model.worlddit import WorldDiT  # noqa: E402
from pipeline.encoders import IMAGE_ENCODER_DEFAULT  # noqa: E402
from pipeline.synthetic import make_raw_suite  # noqa: E402
from pipeline.tiny_encoders import TINY_VIT, save_tiny_encoders  # noqa: E402
from training import TrainConfig, Trainer  # noqa: E402
from training.loader import EpisodeFrames  # noqa: E402
from training.order import DataOrder  # noqa: E402

VIT_B16 = IMAGE_ENCODER_DEFAULT  # the paper's frozen MAE ViT-B/16 (random weights here)
SIM_SUITE = "libero_spatial"
MIN_PART_S = 20  # a part is not started with less of the budget left
HEADING = "### gpu_check: "  # the section's first line, naming the machine (an earlier section may be overwritten)
# Dense bf16 peaks (TFLOP/s) by device-name substring, the first match counting: the MFU's denominator.
PEAK_BF16_TFLOPS = (("H100 PCIe", 756.0), ("H100 NVL", 835.0), ("H100", 989.0), ("H200", 989.0),
                    ("A100", 312.0), ("L40S", 362.0))
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "swiftshader")
CLI = [sys.executable, "-m", "cli"]
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "1"]


@dataclass(frozen=True)
class Sizes:
    """What every part runs at: one H100's sizes, or --cpu's tiny ones."""
    cpu: bool
    device: str                    # the torch device of every part
    image_encoder: str             # stage one's image encoder (random weights)
    dtype: str                     # its compute dtype
    preset: str                    # training preset of the smoke runs and the benchmarks' network
    online_encoder: str            # the encoder bench_training's online baseline runs inside each step
    raw_lengths: tuple[int, ...]   # the smoke runs' LIBERO file: one task, these episode lengths
    train_steps: int               # optimizer steps of each smoke training run (three log rows)
    train_batch: int               # their micro-batch = global batch
    eval_steps: int                # policy steps of the smoke episode
    workers: int                   # loader threads
    bench_episodes: int            # the training benchmarks' cache: episodes x length frames
    bench_length: int
    bench_batch: int               # bench_training's micro-batch
    bench_steps: int               # its timed steps per feed
    loader_batch: int
    loader_rounds: int
    stall_steps: int               # timed steps per condition and round of bench_stall
    stall_rounds: int
    build_args: tuple[str, ...]    # bench/cache_build.py's arguments
    sampler_dtypes: tuple[str, ...]
    sampler_reps: int
    sim_steps: int
    cli_in_process: bool = False   # `worlddit` commands in this process (typer's app): a CPU's process start
                                   # (torch's import) costs more than the tiny work; torchrun still launches
    cap_scale: float = 1.0         # the parts' caps (seconds on one H100) are multiplied by this
    budget_s: float = 450.0        # the whole run's default budget


GPU = Sizes(cpu=False, device="cuda", image_encoder=VIT_B16, dtype="bfloat16", preset="paper",
            online_encoder=VIT_B16, raw_lengths=(40,) * 6, train_steps=30, train_batch=16, eval_steps=24, workers=8,
            bench_episodes=16, bench_length=60, bench_batch=40, bench_steps=6, loader_batch=40, loader_rounds=3,
            stall_steps=8, stall_rounds=3,
            build_args=("--encoder", VIT_B16, "--episodes", "16", "--length", "64", "--batch-size", "64",
                        "--device", "cuda", "--dtype", "bfloat16"),
            sampler_dtypes=("bf16", "fp32"), sampler_reps=5, sim_steps=100)
CPU = Sizes(cpu=True, device="cpu", image_encoder=TINY_VIT, dtype="float32", preset="tiny", online_encoder=BENCH_VIT,
            raw_lengths=(20,) * 6, train_steps=6, train_batch=4, eval_steps=6, workers=2, bench_episodes=4,
            bench_length=24, bench_batch=2, bench_steps=2, loader_batch=8, loader_rounds=1, stall_steps=2,
            stall_rounds=1,
            build_args=("--encoder", TINY_VIT, "--episodes", "2", "--length", "16", "--batch-size", "8",
                        "--device", "cpu", "--dtype", "float32"),
            sampler_dtypes=("fp32",), sampler_reps=1, sim_steps=10, cli_in_process=True, cap_scale=3.0,
            budget_s=1200.0)


class Skipped(Exception):
    """A part that cannot run here or now; its RESULT says why."""


class PartTimeout(BaseException):
    """A part past its cap (a BaseException, so that no `except Exception` inside the part swallows it)."""


@contextlib.contextmanager
def time_limit(seconds: float):
    """PartTimeout in the main thread after `seconds` (a blocked wait, a subprocess included, is interrupted)."""
    def expire(signum, frame):
        raise PartTimeout(f"cut off at its cap of {seconds:.0f} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def peak_tflops(device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    return next((peak for key, peak in PEAK_BF16_TFLOPS if key in name), None)


def last_metrics(run: Path) -> dict:
    """The last row of a training run's metrics.jsonl, its loss checked finite."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    if not rows or not np.isfinite(rows[-1]["loss"]):
        raise RuntimeError(f"{run}: no finite loss logged ({rows[-1:]})")
    return rows[-1]


class Check:
    """One run of the parts: sizes, a work folder, where results go, the budget; what the parts share."""

    def __init__(self, sizes: Sizes, work: Path, out: Path, budget_s: float, command: str):
        self.sizes, self.work, self.out, self.command = sizes, work, out, command
        self.logs = out.with_name(out.stem + "_logs")
        self.logs.mkdir(parents=True, exist_ok=True)
        self.device = torch.device(sizes.device)
        self.start = time.monotonic()
        self.deadline = self.start + budget_s
        self.budget_s = budget_s
        self.results: dict[str, dict] = {}
        self._bench: object = None

    # ---- shared inputs ------------------------------------------------------------------------------------
    @property
    def raw(self) -> Path:
        """The smoke runs' LIBERO-format file (one task)."""
        if not (self.work / "raw").is_dir():
            make_raw_suite(self.work / "raw", [list(self.sizes.raw_lengths)])
        return self.work / "raw"

    @property
    def text_encoder(self) -> Path:
        """A local CLIP text config and tokenizer: what --random-weights needs for the text tower."""
        if not (self.work / "enc").is_dir():
            save_tiny_encoders(self.work / "enc")
        return self.work / "enc" / "text"

    def bench(self) -> SimpleNamespace:
        """The training benchmarks' cache (stage one with a 0-block ViT of ViT-B/16's width, train_throughput's)
        and a trainer of the preset's network on it, made once: a failure fails the first part that asks, and
        the later ones skip (not retried by each)."""
        if self._bench is None:
            try:
                s, work = self.sizes, self.work / "bench"
                cache = make_cache(work, s.bench_episodes, s.bench_length)
                cfg = TrainConfig.preset(s.preset, caches=[cache], out=work / "run", batch_size=s.bench_batch,
                                         grad_accum=1, global_batch=s.bench_batch, workers=s.workers,
                                         device=s.device, shuffle_episodes=4, log_every=10**9)
                self._bench = SimpleNamespace(trainer=Trainer(cfg), cache=cache, raw=work / "raw")
            except Exception as e:
                self._bench = e
                raise
        if isinstance(self._bench, Exception):
            raise Skipped(f"the benchmarks' cache and trainer could not be made: {self._bench!r}")
        return self._bench

    def needs(self, part: str) -> dict:
        """The result of an earlier part this one builds on, or Skipped."""
        result = self.results.get(part)
        if not result or not result["ok"]:
            raise Skipped(f"needs {part}, which did not pass")
        return result

    # ---- commands --------------------------------------------------------------------------------------
    def run(self, name: str, argv: list) -> str:
        """Runs a command (its own process group, killed with the part), its output logged to
        <logs>/<name>.log; returns the output, or raises with its tail."""
        argv = [str(a) for a in argv]
        log = self.logs / f"{name}.log"
        env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
        with open(log, "w") as f:
            f.write(f"$ {shlex.join(argv)}\n")
            f.flush()
            proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, env=env,
                                    start_new_session=True)
            try:
                code = proc.wait()
            finally:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
        output = log.read_text()
        if code:
            tail = " | ".join(output.strip().splitlines()[-6:])
            raise RuntimeError(f"exit {code} ({log.name}): {tail[-1200:]}")
        return output

    def cli(self, name: str, args: list, launcher: list | None = None) -> None:
        """`worlddit ARGS`: a process of its own (under `launcher` if given, e.g. torchrun), or with
        cli_in_process typer's app in this one, its output logged the same way."""
        if launcher is not None or not self.sizes.cli_in_process:
            self.run(name, [*(launcher or CLI), *args])
            return
        from typer.testing import CliRunner

        from cli import app

        result = CliRunner().invoke(app, [str(a) for a in args])
        (self.logs / f"{name}.log").write_text(f"$ worlddit {shlex.join(map(str, args))}\n{result.output}")
        if result.exception is not None and not isinstance(result.exception, SystemExit):
            raise result.exception
        if result.exit_code:
            raise RuntimeError(f"exit {result.exit_code}: {' | '.join(result.output.strip().splitlines()[-6:])}")

    def train(self, name: str, out: Path, *extra: str, launcher: list | None = None) -> dict:
        """`worlddit train` of the smoke cache; the last metrics row and the command's seconds."""
        s = self.sizes
        cache = self.needs("smoke_cache")["cache"]
        start = time.perf_counter()
        self.cli(name, ["train", "--cache", cache, "--out", out, "--preset", s.preset, "--max-steps", s.train_steps,
                        "--batch-size", s.train_batch, "--global-batch", s.train_batch, "--workers", s.workers,
                        "--log-every", s.train_steps // 3, "--save-every", s.train_steps, "--val-every",
                        s.train_steps, "--device", s.device, *extra], launcher)
        return {"command_s": round(time.perf_counter() - start, 1), **last_metrics(out)}


# ---- the parts ----------------------------------------------------------------------------------------------
def smoke_cache(c: Check) -> dict:
    from cache_schemas import open_cache

    s, out = c.sizes, c.work / "cache"
    start = time.perf_counter()
    c.cli("smoke_cache", ["cache", c.raw, "--suite", "custom", "--out", out, "--image-encoder",
                          s.image_encoder, "--random-weights", "--text-encoder", c.text_encoder, "--device", s.device,
                          "--dtype", s.dtype, "--batch-size", 32, "--episodes-per-shard", 2, "--val-fraction", 0.25])
    seconds = time.perf_counter() - start
    cache = open_cache(out, deep=True)  # every chunk's checksum
    computed = cache.encoders["compute_dtype"]
    if computed != s.dtype:
        raise RuntimeError(f"the cache records compute dtype {computed}, not {s.dtype}")
    frames = int(cache.episodes["length"].sum())
    return {"cache": str(out), "frames": frames, "token_dim": cache.token_dim, "compute_dtype": computed,
            "command_s": round(seconds, 1),
            "summary": f"{frames} frames, {s.image_encoder} (random) in {computed}, D={cache.token_dim}, "
                       f"checksums verified; {seconds:.1f} s with start-up"}


def smoke_train(c: Check) -> dict:
    run = c.work / "run"
    m = c.train("smoke_train", run)
    return {"run": str(run), "loss": m["loss"], "samples_per_s": round(m["samples_per_s"], 1),
            "command_s": m["command_s"],
            "summary": f"{c.sizes.train_steps} steps of --preset {c.sizes.preset} (batch {c.sizes.train_batch}): "
                       f"loss {m['loss']:.4f}, {m['samples_per_s']:.1f} samples/s in the last log interval; "
                       f"{m['command_s']:.0f} s with start-up"}


def smoke_torchrun(c: Check) -> dict:
    m = c.train("smoke_torchrun", c.work / "run_torchrun", launcher=[*TORCHRUN, "-m", "cli"])
    backend = "nccl" if c.device.type == "cuda" else "gloo"
    output = c.run("smoke_ddp_probe", [*TORCHRUN, __file__, "--ddp-probe", c.sizes.device])
    probe = json.loads(next(line for line in output.splitlines() if line.startswith("PROBE "))[6:])
    return {"loss": m["loss"], "samples_per_s": round(m["samples_per_s"], 1), "ddp_backend": probe["backend"],
            "ddp_step_ms": probe["step_ms"],
            "summary": f"torchrun train: loss {m['loss']:.4f}, {m['samples_per_s']:.1f} samples/s; a DDP step over "
                       f"{backend}: all-reduce correct, {probe['step_ms']:.1f} ms"}


def ddp_probe(device: str) -> None:
    """Inside torchrun: a process group on the device's backend, one DDP forward/backward and an all-reduce
    checked against its known sum (`PROBE {json}`)."""
    import torch.distributed as dist

    target = torch.device(device if device == "cpu" else f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    backend = "nccl" if target.type == "cuda" else "gloo"
    dist.init_process_group(backend)
    try:
        model = torch.nn.parallel.DistributedDataParallel(
            torch.nn.Linear(64, 64).to(target), device_ids=[target.index] if target.type == "cuda" else None)
        x = torch.randn(32, 64, device=target)
        model(x).square().mean().backward()  # warm-up: buckets and communicators
        sync(target)
        start = time.perf_counter()
        model(x).square().mean().backward()
        sync(target)
        step_ms = 1e3 * (time.perf_counter() - start)
        total = torch.full((4,), float(dist.get_rank() + 1), device=target)
        dist.all_reduce(total)
        world = dist.get_world_size()
        if not torch.allclose(total.cpu(), torch.full((4,), world * (world + 1) / 2)):
            raise RuntimeError(f"all_reduce gave {total.tolist()}")
        print("PROBE " + json.dumps({"backend": backend, "world": world, "step_ms": round(step_ms, 2)}), flush=True)
    finally:
        dist.destroy_process_group()


def smoke_eval(c: Check) -> dict:
    run, out = c.needs("smoke_train")["run"], c.work / "eval"
    c.cli("smoke_eval", ["eval", run, "--suite", SIM_SUITE, "--out", out, "--tasks", 0, "--episodes-per-task",
                         1, "--max-steps", c.sizes.eval_steps, "--device", c.sizes.device])
    [episode] = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    if episode["error"] is not None or episode["steps"] != c.sizes.eval_steps:
        raise RuntimeError(f"episode: {episode}")
    return {"episode_s": round(episode["seconds"], 2), "steps": episode["steps"],
            "summary": f"one {SIM_SUITE} episode of {episode['steps']} policy steps in {episode['seconds']:.1f} s "
                       f"({c.sizes.preset} network, random {c.sizes.image_encoder})"}


def bench_training(c: Check) -> dict:
    s, b = c.sizes, c.bench()
    args = SimpleNamespace(workers=s.workers, steps=s.bench_steps, batch_size=s.bench_batch)
    r = training_rates(b.trainer, b.raw, args, encoder=s.online_encoder)
    peak = peak_tflops(c.device)
    mfu = r["cache_samples_per_s"] * r["train_gflop_per_sample"] / (peak * 1e3) if peak else None
    return {**r, "peak_tflops": peak, "mfu": None if mfu is None else round(mfu, 4),
            "summary": f"{s.preset} network, batch {s.bench_batch}: {r['cache_samples_per_s']:.1f} samples/s from the "
                       f"cache against {r['online_samples_per_s']:.1f} with online {s.online_encoder} encoding = "
                       f"{r['speedup']:.2f}x (FLOP counts predict {r['flop_speedup']:.2f}x); "
                       + (f"MFU {mfu:.1%} of {peak:g} TFLOP/s" if mfu is not None else "no MFU (no known GPU peak)")}


def bench_loader(c: Check) -> dict:
    s, b = c.sizes, c.bench()
    r = loader_rates(b.trainer, b.cache, SimpleNamespace(loader_batch_size=s.loader_batch, workers=s.workers,
                                                         rounds=s.loader_rounds))
    step = c.results.get("bench_training", {}).get("cache_samples_per_s")  # what one training step consumes
    parts = []
    for m in ("window", "episode"):
        if step:
            r[f"{m}_over_step"] = round(r[f"{m}_windows_per_s"] / step, 2)
            r[f"{m}_preloaded_over_step"] = round(r[f"{m}_preloaded_windows_per_s"] / step, 2)
        parts.append(f"{m} {r[f'{m}_windows_per_s']:.0f} windows/s = {r[f'{m}_of_raw_read']:.0%} of raw "
                     f"(preloaded {r[f'{m}_preloaded_windows_per_s']:.0f})")
    need = f"; the step consumes {step:.1f} windows/s" if step else ""
    return {**r, "step_windows_per_s": step,
            "summary": f"{'; '.join(parts)}; raw read {r['raw_read_mb_per_s']:.0f} MB/s, goal 80%; episode "
                       f"buffer reads alone {r['episode_buffer_reads_of_raw_read']:.0%} of raw{need}"}


class BackgroundBuffers:
    """Episode mode's next-buffer work in one thread, buffer after buffer, while a step is timed: `load(eps)`
    for each buffer of the order's epoch 1 in turn; `buffers` counts those done."""

    def __init__(self, load: Callable, groups: list[np.ndarray]):
        self.load, self.groups, self.buffers = load, groups, 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True, name="gpu-check-buffers")
        self.error: Exception | None = None

    def _loop(self) -> None:
        try:
            while not self.stop.is_set():
                self.load(self.groups[self.buffers % len(self.groups)])
                self.buffers += 1
        except Exception as e:  # reported by __exit__, in the main thread
            self.error = e

    def __enter__(self) -> "BackgroundBuffers":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()
        if self.error is not None and exc[0] is None:
            raise self.error


class PinnedSideStream:
    """The remedy docs/CACHE_SCALE.md names, prototyped here to be measured: a buffer read into host memory,
    then copied to the GPU through one reused pinned staging buffer on a side stream, so the default stream
    (where training runs) never carries the copy and the host never copies from pageable memory."""

    def __init__(self, index, device: torch.device, workers: int):
        self.index, self.device, self.workers = index, device, workers
        self.stream = torch.cuda.Stream(device)
        self.staging = torch.empty(0, dtype=torch.uint8, pin_memory=True)

    def __call__(self, episodes: np.ndarray) -> dict[str, torch.Tensor]:
        host = EpisodeFrames(self.index, episodes, torch.device("cpu"), self.workers, recycle=True)
        out = {}
        for name, t in host.store.items():
            flat = t.reshape(-1).view(torch.uint8)
            self.stream.synchronize()  # the staging buffer's previous copy has landed
            if self.staging.numel() < flat.numel():
                self.staging = torch.empty(flat.numel(), dtype=torch.uint8, pin_memory=True)
            staged = self.staging[:flat.numel()]
            staged.copy_(flat)
            with torch.cuda.stream(self.stream):
                out[name] = staged.to(self.device, non_blocking=True)
        self.stream.synchronize()
        return out


def bench_stall(c: Check) -> dict:
    """Median step time, fed from the train split held on the device (no transfer of its own), with nothing
    in the background, with episode buffers read into host memory in the background, and read then copied
    to the device as episode mode does (and, on CUDA, through PinnedSideStream); conditions interleaved in
    rounds so that load shifts hit all alike."""
    s, b = c.sizes, c.bench()
    trainer, device, w = b.trainer, c.device, s.workers
    order = DataOrder(trainer.index, "episode", batch_size=s.bench_batch, grad_accum=1, seed=0, shuffle_episodes=4)
    groups = [eps for eps, _ in order.episode_groups(1)]
    store = EpisodeFrames(trainer.index, order.episodes, device, w)
    rng = np.random.default_rng(0)

    def feed():
        while True:
            yield store.gather(rng.choice(order.windows, s.bench_batch))

    loads = {"none": None, "read": partial(EpisodeFrames, trainer.index, device=torch.device("cpu"), workers=w,
                                           recycle=True)}
    if device.type == "cuda":  # on a CPU, "read and copy" is the read: no copy to measure
        loads["read_and_copy"] = partial(EpisodeFrames, trainer.index, device=device, workers=w, recycle=True)
        loads["pinned_side_stream"] = PinnedSideStream(trainer.index, device, w)
    def step_done():  # the default stream only, where the step runs: the side stream's copies are not the step's
        if device.type == "cuda":
            torch.cuda.current_stream(device).synchronize()

    batches, times, buffers = feed(), {k: [] for k in loads}, {k: 0 for k in loads}
    for _ in range(s.stall_rounds):
        for name, load in loads.items():
            with BackgroundBuffers(load, groups) if load else contextlib.nullcontext() as bg:
                trainer.train_step(batches)  # warm-up, and the background under way
                for _ in range(s.stall_steps):
                    step_done()
                    start = time.perf_counter()
                    trainer.train_step(batches)
                    step_done()
                    times[name].append(time.perf_counter() - start)
            buffers[name] += bg.buffers if load else 0
    median = {k: float(np.median(v)) for k, v in times.items()}
    r = {"step_ms": {k: round(1e3 * v, 2) for k, v in median.items()},
         "over_none": {k: round(v / median["none"], 3) for k, v in median.items() if k != "none"},
         "background_buffers": {k: v for k, v in buffers.items() if k != "none"},
         "buffer_mb": round(EpisodeFrames.nbytes(trainer.index, groups[0]) / 1e6, 1)}
    stalls = ", ".join(f"{k} {v:.2f}x" for k, v in r["over_none"].items())
    return {**r, "summary": f"step {median['none'] * 1e3:.1f} ms alone; with background buffers "
                            f"({r['buffer_mb']:.0f} MB each): {stalls}"}


def bench_cache_build(c: Check) -> dict:
    with open(c.logs / "bench_cache_build.log", "w") as log, contextlib.redirect_stdout(log):
        r = cache_build_bench(list(c.sizes.build_args))
    return {**r, "summary": f"{r['encoder']} {r['dtype']}: steady {r['steady_frames_per_s']:.0f} frames/s against "
                            f"the bare encoder's {r['bare_encoder_frames_per_s']:.0f} = {r['steady_ratio']:.2f} "
                            f"(goal 0.9); whole command {r['whole_ratio']:.2f}, start-up {r['startup_s']:.1f} s"}


def bench_sampler(c: Check) -> dict:
    s = c.sizes
    cfg = WorldDiTConfig.tiny() if s.cpu else WorldDiTConfig.paper()
    torch.manual_seed(0)
    base = WorldDiT(cfg).eval()
    rows = []
    precision = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("highest")  # fp32 as evaluation runs it (training's trainer allows TF32)
    try:
        with torch.inference_mode():
            for dtype in s.sampler_dtypes:
                net = copy.deepcopy(base).to(c.device, DTYPES[dtype])
                for batch in (1, 16):
                    obs = make_obs(cfg, batch, c.device, DTYPES[dtype])
                    cached = chunk_latency(net, obs, True, s.sampler_reps)
                    full = chunk_latency(net, obs, False, s.sampler_reps)
                    rows.append({"dtype": dtype, "batch": batch, "cached_ms": round(1e3 * cached, 2),
                                 "full_ms": round(1e3 * full, 2), "speedup": round(full / cached, 2)})
    finally:
        torch.set_float32_matmul_precision(precision)
    text = "; ".join(f"{r['dtype']} batch {r['batch']}: {r['cached_ms']:.1f} ms cached, {r['full_ms']:.1f} full "
                     f"({r['speedup']:.1f}x)" for r in rows)
    return {"rows": rows, "flow_steps": cfg.num_flow_steps,
            "summary": f"one chunk ({cfg.num_flow_steps} Euler steps): {text}"}


def gl_renderer() -> str:
    """The current OpenGL context's renderer (the one MuJoCo just rendered with)."""
    try:
        from OpenGL import GL

        return GL.glGetString(GL.GL_RENDERER).decode()
    except Exception as e:  # no context current, or no PyOpenGL: said in the result
        return f"unknown ({type(e).__name__})"


def bench_sim(c: Check) -> dict:
    from simulator import LiberoEnv

    action = np.array([0, 0, 0, 0, 0, 0, -1.0])
    r = {}
    for render in (False, True):
        start = time.perf_counter()
        with contextlib.closing(LiberoEnv(SIM_SUITE, 0, render=render)) as env:
            env.reset(0)
            env.step(action)  # warm-up
            reset = time.perf_counter() - start
            if render:
                r["renderer"] = gl_renderer()
            start = time.perf_counter()
            for _ in range(c.sizes.sim_steps):
                env.step(action)
            r["rendered" if render else "physics"] = {"steps_per_s": round(c.sizes.sim_steps / (time.perf_counter()
                                                                                               - start), 1),
                                                      "reset_s": round(reset, 2)}
    if not c.sizes.cpu and any(k in r["renderer"].lower() for k in SOFTWARE_RENDERERS):
        raise RuntimeError(f"EGL renders in software ({r['renderer']}), not on the GPU: install the NVIDIA EGL "
                           f"driver (libEGL_nvidia) or set MUJOCO_EGL_DEVICE_ID")
    rendered, physics = r["rendered"]["steps_per_s"], r["physics"]["steps_per_s"]
    r["rendered_over_physics"] = round(rendered / physics, 3)
    return {**r, "summary": f"{rendered:.0f} steps/s rendering both cameras on {r['renderer']} against "
                            f"{physics:.0f} physics alone ({r['rendered_over_physics']:.2f}x); reset "
                            f"{r['rendered']['reset_s']:.1f} s"}


def smoke_compile(c: Check) -> dict:
    eager = c.needs("smoke_train")
    m = c.train("smoke_compile", c.work / "run_compiled", "--compile")
    ratio = m["samples_per_s"] / eager["samples_per_s"]
    return {"loss": m["loss"], "samples_per_s": round(m["samples_per_s"], 1), "over_eager": round(ratio, 3),
            "command_s": m["command_s"],
            "summary": f"--compile: {m['samples_per_s']:.1f} samples/s in the last log interval against eager "
                       f"{eager['samples_per_s']:.1f} = {ratio:.2f}x; loss {m['loss']:.4f}; {m['command_s']:.0f} s "
                       f"with compilation"}


@dataclass(frozen=True)
class Part:
    name: str
    run: Callable[[Check], dict]
    cap_s: float                   # seconds on one H100 before it is cut off
    needs: tuple[str, ...] = ()    # earlier parts it builds on (`--parts` adds them)
    gpu_only: str = ""             # why --cpu skips it unless named in --parts ("" runs everywhere)


PARTS = [Part("smoke_cache", smoke_cache, 90),
         Part("smoke_train", smoke_train, 90, ("smoke_cache",)),
         Part("smoke_torchrun", smoke_torchrun, 90, ("smoke_cache",), "NCCL (here: 4 process starts for gloo)"),
         Part("smoke_eval", smoke_eval, 120, ("smoke_cache", "smoke_train"), "EGL on the GPU (Mesa here is slow)"),
         Part("bench_training", bench_training, 90),
         Part("bench_loader", bench_loader, 75),
         Part("bench_stall", bench_stall, 75),
         Part("bench_cache_build", bench_cache_build, 90),
         Part("bench_sampler", bench_sampler, 60),
         Part("bench_sim", bench_sim, 90, (), "EGL on the GPU (Mesa here is slow)"),
         Part("smoke_compile", smoke_compile, 240, ("smoke_cache", "smoke_train"),
              "CUDA (inductor's C++ build on a CPU takes minutes)")]


def select(names: list[str] | None) -> list[Part]:
    """The parts named, with the parts they need, in PARTS order; all when None."""
    if names is None:
        return PARTS
    known = {p.name: p for p in PARTS}
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise SystemExit(f"gpu_check: unknown parts {unknown}; choose from {', '.join(known)}")
    wanted = set(names)
    for p in reversed(PARTS):
        if p.name in wanted:
            wanted |= set(p.needs)
    return [p for p in PARTS if p.name in wanted]


def run_part(c: Check, part: Part, named: bool) -> dict:
    """One part under its cap: its RESULT row (printed, kept, and written to the markdown at once)."""
    left = c.deadline - time.monotonic()
    start = time.perf_counter()
    row: dict = {"part": part.name}
    try:
        if c.sizes.cpu and part.gpu_only and not named:
            raise Skipped(f"needs {part.gpu_only}: --cpu skips it unless named in --parts")
        if left < MIN_PART_S:
            raise Skipped(f"the budget of {c.budget_s:.0f} s is spent ({left:.0f} s left)")
        with time_limit(min(part.cap_s * c.sizes.cap_scale, left)):
            row |= {"ok": True, "status": "ok", **part.run(c)}
    except Skipped as e:
        row |= {"ok": False, "status": "skipped", "summary": f"skipped: {e}"}
    except PartTimeout as e:
        row |= {"ok": False, "status": "timeout", "summary": str(e), "error": str(e)}
    except Exception as e:
        error = f"{type(e).__name__}: {e}"
        row |= {"ok": False, "status": "failed", "summary": error, "error": error}
        import traceback

        traceback.print_exc()
    row["seconds"] = round(time.perf_counter() - start, 1)
    c.results[part.name] = row
    print("RESULT " + json.dumps(row), flush=True)
    write_rows(c)
    return row


def environment(device: torch.device) -> str:
    torch_line = f"torch {torch.__version__}"
    if device.type != "cuda":
        return f"CPU ({os.cpu_count()} cores), {torch_line}"
    props = torch.cuda.get_device_properties(device)
    return (f"{props.name} ({props.total_memory / 2**30:.0f} GiB), {torch_line}, CUDA {torch.version.cuda}, "
            f"cuDNN {torch.backends.cudnn.version()}")


def write_rows(c: Check) -> None:
    """The section for docs/GPU_RESULTS.md (--out) and the RESULT rows (.jsonl beside it), as they stand."""
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"{HEADING}{environment(c.device)}, {when}", "",
             f"`{c.command}`: {time.monotonic() - c.start:.0f} s of a {c.budget_s:.0f} s budget", "",
             "| part | status | measured (against its baseline) | s |", "|---|---|---|---:|"]
    for r in c.results.values():
        summary = str(r.get("summary", "")).replace("|", "\\|").replace("\n", " ")
        lines.append(f"| {r['part']} | {r['status']} | {summary} | {r['seconds']:.0f} |")
    c.out.write_text("\n".join(lines) + "\n")
    c.out.with_suffix(".jsonl").write_text("".join(json.dumps(r) + "\n" for r in c.results.values()))


def default_out() -> Path:
    return Path(os.environ["OUT"] if os.environ.get("OUT") else tempfile.gettempdir()) / "gpu_check.md"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cpu", action="store_true", help="tiny sizes on the CPU (CI); parts that need a GPU skipped")
    p.add_argument("--out", type=Path, default=None, help="markdown rows (default $OUT/gpu_check.md, else in /tmp)")
    p.add_argument("--parts", default=None, help="comma-separated parts to run (with those they need)")
    p.add_argument("--budget", type=float, default=None, help="seconds for the whole run (default 450; --cpu 1200)")
    p.add_argument("--keep", action="store_true", help="keep the work folder (caches, runs) and print its path")
    p.add_argument("--ddp-probe", default=None, help=argparse.SUPPRESS)  # inside torchrun (smoke_torchrun)
    args = p.parse_args()
    if args.ddp_probe:
        ddp_probe(args.ddp_probe)
        return 0
    sizes = CPU if args.cpu else GPU
    if not sizes.cpu and not torch.cuda.is_available():
        raise SystemExit("gpu_check: CUDA is not available here; --cpu runs the tiny CPU version")
    named = None if args.parts is None else [n.strip() for n in args.parts.split(",") if n.strip()]
    parts = select(named)
    out = (args.out or default_out()).resolve()
    if out.is_file() and not out.read_text().startswith(HEADING):
        raise SystemExit(f"gpu_check: {out} is not an earlier gpu_check section and would be overwritten: choose "
                         f"another --out (paste the section into docs/GPU_RESULTS.md)")
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="gpu_check_"))
    command = shlex.join(["python", "bench/gpu_check.py", *sys.argv[1:]])
    check = Check(sizes, work, out, args.budget or sizes.budget_s, command)
    print(f"gpu_check: {environment(check.device)}; {len(parts)} parts, budget {check.budget_s:.0f} s; rows to {out}",
          flush=True)
    try:
        rows = [run_part(check, part, named is not None and part.name in named) for part in parts]
    finally:
        if args.keep:
            print(f"gpu_check: work folder kept: {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    summary = summarize(rows)
    print("SUMMARY " + json.dumps({**summary, "seconds": round(time.monotonic() - check.start, 1), "out": str(out)}),
          flush=True)
    return 1 if summary["failed"] else 0


def summarize(rows: list[dict]) -> dict[str, list[str]]:
    """The parts by outcome: `failed` (a failure or a timeout) makes the exit status 1."""
    return {"ok": [r["part"] for r in rows if r["ok"]],
            "failed": [r["part"] for r in rows if r["status"] in ("failed", "timeout")],
            "skipped": [r["part"] for r in rows if r["status"] == "skipped"]}


if __name__ == "__main__":
    sys.exit(main())
