"""Latency of one action chunk (encoders + 20 Euler steps) for the `paper` network: context-cached sampler vs
running the DiT over the whole sequence every step, fp32 and bf16 weights, batch 1 and 16.

    python bench/sampler.py [--batch 1 16] [--reps 3] [--device auto] [--threads N]

Prints a table and, last, one line `RESULT {json}`. Weights are random: latency does not depend on them.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from model.config import WorldDiTConfig  # noqa: E402
from model.flow import sample_actions  # noqa: E402
from model.worlddit import WorldDiT  # noqa: E402

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def make_obs(cfg: WorldDiTConfig, batch: int, device: torch.device, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    c, t = cfg.context_steps, 1 + cfg.num_patches
    shapes = {"primary_tokens": (batch, c, t, cfg.token_dim), "wrist_tokens": (batch, c, t, cfg.token_dim),
              "state_ee": (batch, c, 6), "state_gripper": (batch, c, 2), "text_embeds": (batch, cfg.text_dim)}
    return {k: torch.randn(s, generator=g).to(device, dtype) for k, s in shapes.items()}


def chunk_latency(net: WorldDiT, obs: dict[str, torch.Tensor], use_cache: bool, reps: int) -> float:
    """Median seconds per chunk over `reps` timed runs, after one warm-up run."""
    def once() -> float:
        if obs["state_ee"].is_cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        sample_actions(net, obs, net.config.num_flow_steps, torch.Generator().manual_seed(0), use_cache)
        if obs["state_ee"].is_cuda:
            torch.cuda.synchronize()
        return time.perf_counter() - start

    once()
    return statistics.median(once() for _ in range(reps))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--dtype", nargs="+", default=list(DTYPES), choices=list(DTYPES))
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          "cpu" if args.device == "auto" else args.device)
    cfg = WorldDiTConfig.paper()
    torch.manual_seed(0)
    base = WorldDiT(cfg).eval()
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu, {torch.get_num_threads()} threads"
    print(f"paper preset, {cfg.num_flow_steps} Euler steps per chunk, {where}, median of {args.reps}")
    print(f"{'dtype':>5} {'batch':>5} {'cached s':>10} {'full s':>10} {'speedup':>9}", flush=True)
    rows = []
    with torch.inference_mode():
        for dname in args.dtype:
            net = copy.deepcopy(base).to(device, DTYPES[dname])
            for batch in args.batch:
                obs = make_obs(cfg, batch, device, DTYPES[dname])
                cached = chunk_latency(net, obs, True, args.reps)
                full = chunk_latency(net, obs, False, args.reps)
                rows.append({"dtype": dname, "batch": batch, "cached_s": round(cached, 4),
                             "full_s": round(full, 4), "speedup": round(full / cached, 2)})
                print(f"{dname:>5} {batch:>5} {cached:>10.4f} {full:>10.4f} {full / cached:>8.2f}x", flush=True)
    print("RESULT " + json.dumps({"device": where, "steps": cfg.num_flow_steps, "reps": args.reps, "rows": rows}))

if __name__ == "__main__":
    main()
