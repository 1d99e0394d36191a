"""The training loop (`worlddit train`): one process, or one per GPU under torchrun (DDP, rank 0 writes).

Only the trainable policy is built: the frozen encoders' work is already in the cache. Everything random is a
pure function of (seed, step): the data order (training/order.py), the flow noise of each micro-batch, and the
initial weights; a checkpoint therefore resumes exactly."""

from __future__ import annotations

import contextlib
import functools
import math
import time
from dataclasses import replace
from operator import attrgetter
from pathlib import Path
from typing import Optional

import torch
import torch.distributed as dist
from torch import nn

from cache_schemas import SCHEMA_VERSION, v1
from common.devices import resolve_device
from common.distributed import Dist
from common.errors import ConfigError
from common.files import atomic_write_json
from common.interrupt import DeferredInterrupt
from common.progress import progress
from model.batch import RGB_TARGET
from model.config import PRESETS, WorldDiTConfig
from model.policy import WorldDiTPolicy
from training.checkpoint import (CheckpointError, latest_checkpoint, load_checked, load_train_state,
                                 save_checkpoint)
from training.config import RESUME_FIELDS, TrainConfig
from training.data import Geometry, WindowIndex, open_caches, pooled_stats, task_instructions
from training.loader import eval_batches, micro_batches, preloaded
from training.metrics_log import MetricsLog
from training.optim import build_ema, build_optimizer, build_scheduler
from training.order import DataOrder, noise_seed

LOSSES = ("loss", "loss_action", "loss_rgb")
TRAIN_CONFIG = "train_config.json"  # the run's settings, in its folder
VAL_STREAM = 1  # noise stream of validation batches (training uses 0)


def shares_of(flat: dict[str, torch.Tensor], prefix: str) -> dict[str, float]:
    """Each vector's share of their sum: <g_name, g> / |g|^2, keyed prefix + name."""
    total = sum(flat.values())
    norm = total.square().sum().clamp_min(1e-30)
    return {f"{prefix}{name}": (g @ total / norm).item() for name, g in flat.items()}


class Trainer:
    def __init__(self, cfg: TrainConfig):
        self.dist = Dist.from_env()
        self.cfg = cfg = cfg.for_world(self.dist.world)  # the accumulation that makes the global batch
        self.device = resolve_device(cfg.device)
        if self.dist.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
            torch.set_float32_matmul_precision("high")
        self.bf16 = cfg.bf16 if cfg.bf16 is not None else self.device.type == "cuda"

        self.caches = open_caches(cfg.caches)
        self.encoders = self.caches[0].encoders
        self.instructions = task_instructions(self.caches)
        self.index = WindowIndex(self.caches, Geometry(cfg.network.context_steps, cfg.network.horizon,
                                                        cfg.pad_start))
        self.order = DataOrder(self.index, cfg.shuffle, cfg.batch_size, cfg.grad_accum, cfg.seed,
                               self.dist.rank, self.dist.world, cfg.shuffle_episodes)
        self.steps_per_epoch = self.order.steps_per_epoch
        self.total_steps = cfg.max_steps or math.ceil(cfg.epochs * self.steps_per_epoch)
        warmup = cfg.warmup_steps if cfg.warmup_steps is not None else round(cfg.warmup_epochs * self.steps_per_epoch)
        self.warmup_steps = warmup

        resume_from = latest_checkpoint(cfg.out) if cfg.resume else None
        self.source = resume_from or cfg.init
        if not cfg.resume and latest_checkpoint(cfg.out) is not None:
            raise CheckpointError(f"{cfg.out} already holds checkpoints: pass --resume to continue that run, "
                                  f"or choose another --out")
        torch.manual_seed(cfg.seed)
        self.policy = self._build_policy(resume_from or cfg.init).to(self.device)
        self.ema = build_ema(self.policy, cfg.ema_decay) if cfg.ema_decay else None
        self.optimizer = build_optimizer(self.policy, cfg, self.device)
        self.scheduler = build_scheduler(self.optimizer, cfg, warmup, self.total_steps)
        self.rgb_keep = self._rgb_keep()
        self.step = 0
        self.grad_shares: dict[str, float] = {}  # of the last step, when it was a log step (rank 0)
        if resume_from is not None:
            self._restore(resume_from)
        if cfg.compile:
            self.policy.net.compile()
        # The loss runs through the policy's forward (= compute_loss), which is what DDP synchronizes.
        self.objective = self.policy
        if self.dist.world > 1:
            self.objective = nn.parallel.DistributedDataParallel(
                self.policy, device_ids=[self.device.index] if self.device.type == "cuda" else None)

    # ---- setup ------------------------------------------------------------------------------------------
    def _build_policy(self, source: Optional[Path]) -> WorldDiTPolicy:
        """A fresh policy, or one whose network weights come from `source` (--init or --resume).
        The normalization statistics are the caches' (cfg.stats "caches": standardized to the data trained on,
        so the flow's targets match its N(0, I) prior) or, with "init", those `source` was trained with (the
        network's step-0 inputs and outputs unchanged); docs/REPRODUCING.md."""
        settings, stats = self.cfg.network, pooled_stats(self.caches)
        if source is None:
            if settings.preset not in PRESETS:
                raise ConfigError(f"unknown network preset {settings.preset!r}; choose from {sorted(PRESETS)}")
            net = PRESETS[settings.preset](token_dim=self.caches[0].token_dim, text_dim=self.caches[0].text_dim,
                                           num_patches=self.encoders["image"]["num_tokens"] - 1,
                                           **settings.overrides())
            return WorldDiTPolicy(net, stats)
        loaded, meta = load_checked(source, self.encoders)
        net: WorldDiTConfig = loaded.config
        if (net.context_steps, net.horizon) != (settings.context_steps, settings.horizon):
            raise CheckpointError(f"{source} has C={net.context_steps}, H={net.horizon}; this run asks for "
                                  f"C={settings.context_steps}, H={settings.horizon}")
        if settings.rgb_patches not in (None, net.rgb_patches_per_camera):
            raise CheckpointError(f"{source} predicts {net.rgb_patches_per_camera} RGB patches per camera; this "
                                  f"run asks for {settings.rgb_patches}")
        policy = WorldDiTPolicy(replace(net, **settings.overrides()),
                                loaded.stats if self.cfg.stats == "init" else stats)
        policy.net.load_state_dict(loaded.net.state_dict())
        return policy

    @property
    def global_batch(self) -> int:
        """Windows per optimizer step over all ranks."""
        return self.cfg.batch_size * self.cfg.grad_accum * self.dist.world

    @functools.cached_property
    def preload(self):
        """The --preload store, read on first use (the first training step), not when the trainer is built: a
        dry run, or a trainer only validated, never reads the train split into memory."""
        return preloaded(self.cfg.preload, self.order, self.device, self.cfg.workers,
                         log=print if self.dist.main else lambda line: None)

    def _rgb_keep(self) -> Optional[torch.Tensor]:
        """Positions in a batch's rgb_target (both cameras' cached patches) of those the network predicts;
        None for all of them."""
        net, target = self.policy.config, self.caches[0].manifest["preprocessing"]["rgb_target"]
        cached = len(target["patch_indices"])
        if not net.use_rgb or net.rgb_patches_per_camera == cached:
            return None
        keep = v1.target_subgrid(target, net.rgb_patches_per_camera)
        return torch.tensor(keep + [cached + k for k in keep], device=self.device)

    def _restore(self, checkpoint: Path) -> None:
        state = load_train_state(checkpoint)
        saved = TrainConfig.from_dict(state["config"])
        changed = [f"{f}: recorded {attrgetter(f)(saved)!r}, now {attrgetter(f)(self.cfg)!r}" for f in RESUME_FIELDS
                   if attrgetter(f)(saved) != attrgetter(f)(self.cfg)]
        if state["world"] != self.dist.world:
            changed.append(f"world size: recorded {state['world']}, now {self.dist.world}")
        if changed:
            raise CheckpointError(f"--resume from {checkpoint}: the run was made with other settings "
                                  f"({'; '.join(changed)}); resuming would not be exact")
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.ema is not None:
            loaded, _ = load_checked(checkpoint / "ema", self.encoders)
            self.ema.module.load_state_dict(loaded.state_dict())
            self.ema.n_averaged.fill_(state["ema_n_averaged"])
        torch.set_rng_state(state["rng"]["torch"])
        if self.device.type == "cuda" and "cuda" in state["rng"]:
            torch.cuda.set_rng_state(state["rng"]["cuda"], self.device)
        self.step = state["step"]

    def plan(self) -> str:
        """What run() would do, in lines: network, data, batch, schedule, checkpoints (`train --dry-run`)."""
        cfg, net, index = self.cfg, self.policy.config, self.index
        params = sum(p.numel() for p in self.policy.parameters())
        train, val = len(self.order.windows), len(index.windows("val"))
        source = (f"resumed from {self.source} at step {self.step}" if cfg.resume and self.source else
                  f"weights from {self.source}, statistics of the {cfg.stats}" if self.source else
                  f"fresh (seed {cfg.seed})")
        return "\n".join([
            f"[train] network  {cfg.network.preset}: {params / 1e6:.3f}M trainable parameters (hidden {net.hidden}, "
            f"depth {net.depth}, C={net.context_steps}, H={net.horizon}, {net.rgb_tokens} RGB tokens), {source}",
            f"[train] data     {', '.join(str(c.root) for c in self.caches)}: {train} train windows"
            f"{' (start-padded)' if cfg.pad_start else ''} over {len(self.order.episodes)} episodes, {val} val "
            f"windows; shuffle {cfg.shuffle}, {cfg.workers} loader threads, preload {cfg.preload}",
            f"[train] batch    global batch {self.global_batch} = {cfg.batch_size} "
            f"micro x {cfg.grad_accum} accumulation x {self.dist.world} world",
            f"[train] schedule {self.total_steps} steps ({self.steps_per_epoch} steps/epoch), lr {cfg.lr:g} with "
            f"{self.warmup_steps} warmup steps, cosine to {cfg.lr * cfg.min_lr_ratio:g}; weight decay "
            f"{cfg.weight_decay:g}, grad clip {cfg.max_grad_norm:g}, loss {net.w_action:g} x action + "
            f"{net.w_rgb:g} x RGB ({net.loss_reduction} reduction, objective {cfg.network.objective}); "
            f"{self.device}{' bf16' if self.bf16 else ''}"
            f"{', compiled' if cfg.compile else ''}",
            f"[train] output   {cfg.out}: a checkpoint every {cfg.save_every} steps, the last {cfg.keep} kept"
            f"{f', EMA {cfg.ema_decay:g}' if cfg.ema_decay else ''}; validation every {cfg.val_every} steps "
            f"on {cfg.val_batches or 'all'} batches"])

    # ---- checkpoints --------------------------------------------------------------------------------------
    def _save(self) -> Path:
        epoch, position = divmod(self.step, self.steps_per_epoch)
        rng = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        state = {"step": self.step, "epoch": epoch, "data_position": {"epoch": epoch, "step_in_epoch": position,
                 "micro_batch": position * self.cfg.grad_accum, "mode": self.cfg.shuffle},
                 "world": self.dist.world, "config": self.cfg.to_dict(), "rng": rng,
                 "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict()}
        if self.ema is not None:
            state["ema_n_averaged"] = int(self.ema.n_averaged)
        meta = {"train": self.cfg.to_dict(), "step": self.step, "epoch": epoch, "encoders": self.encoders,
                "cache": {"schema_version": SCHEMA_VERSION, "suites": [c.suite for c in self.caches],
                          "paths": [str(c.root) for c in self.caches], "instructions": self.instructions}}
        return save_checkpoint(self.cfg.out, self.step, self.policy, self.ema, state, meta, self.cfg.keep)

    # ---- steps ------------------------------------------------------------------------------------------
    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16)

    def _to_device(self, batch: dict) -> dict:
        """The batch as read, on the device, its RGB targets cut to the network's patches, then decoded there
        (normalized targets, float tokens): the bytes that cross are the stored ones."""
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        if self.rgb_keep is not None:
            batch[RGB_TARGET] = batch[RGB_TARGET][:, self.rgb_keep]
        return self.index.decode(batch)

    def _generator(self, *key: int) -> torch.Generator:
        return torch.Generator(self.device).manual_seed(noise_seed(*key))

    def gradient_shares(self, batch: dict, generator: torch.Generator) -> dict[str, float]:
        """Each weighted loss term's share of the gradient on one micro-batch: <g_term, g> / |g|^2 (the shares
        sum to 1; a negative one pulls against the other term). Once AdamW holds second moments, also its share
        of the step on the weights both terms reach (`step_share_*`): the same over AdamW's scaled gradients
        g / (sqrt(v_hat) + eps), because AdamW sizes each weight's step by that weight's own gradient scale, so
        a term small in the raw gradient can still steer weights the other term barely moves. Extra backward
        passes on this rank only, and outside DDP, so training's gradients and noise are untouched."""
        params = [p for p in self.policy.parameters() if p.requires_grad]
        with self._autocast():
            losses = self.policy.compute_loss(batch, generator)
        net = self.policy.config
        terms = {"action": net.w_action * losses["loss_action"], "rgb": net.w_rgb * losses["loss_rgb"]}
        grads = {name: torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
                 for name, term in terms.items() if term.requires_grad}
        flat = {name: torch.cat([(x if x is not None else torch.zeros_like(p)).float().flatten()
                                 for x, p in zip(g, params)]) for name, g in grads.items()}
        shares = {f"grad_share_{name}": 0.0 for name in terms} | shares_of(flat, "grad_share_")
        both = [i for i in range(len(params)) if all(g[i] is not None for g in grads.values())]
        scale = self._adamw_scale([params[i] for i in both]) if both and len(grads) == len(terms) else None
        if scale is not None:
            shares |= shares_of({name: torch.cat([g[i].float().flatten() for i in both]) * scale
                                 for name, g in grads.items()}, "step_share_")
        return shares

    def _adamw_scale(self, params: list[nn.Parameter]) -> Optional[torch.Tensor]:
        """AdamW's per-weight step scale 1 / (sqrt(v_hat) + eps), flat in the order of `params`; None before
        its first step."""
        group_of = {id(p): group for group in self.optimizer.param_groups for p in group["params"]}
        scales = []
        for p in params:
            state, group = self.optimizer.state.get(p, {}), group_of[id(p)]
            if "exp_avg_sq" not in state:
                return None
            v_hat = state["exp_avg_sq"].float() / (1 - group["betas"][1] ** float(state["step"]))
            scales.append((1 / (v_hat.sqrt() + group["eps"])).flatten())
        return torch.cat(scales)

    def train_step(self, batches) -> torch.Tensor:
        """One optimizer step over grad_accum micro-batches; returns [loss, loss_action, loss_rgb, grad_norm].
        On a log step rank 0 also measures the terms' gradient shares on its first micro-batch."""
        cfg, sums = self.cfg, torch.zeros(3, device=self.device)
        self.policy.train()
        self.grad_shares = {}
        for k in range(cfg.grad_accum):
            batch = self._to_device(next(batches))
            if k == 0 and self.dist.main and (self.step + 1) % cfg.log_every == 0:
                self.grad_shares = self.gradient_shares(batch, self._generator(cfg.seed, self.step,
                                                                                self.order.micro_batch_id(k)))
            last = k == cfg.grad_accum - 1
            sync = self.objective.no_sync() if self.dist.world > 1 and not last else contextlib.nullcontext()
            with sync:
                with self._autocast():
                    losses = self.objective(batch, self._generator(cfg.seed, self.step, self.order.micro_batch_id(k)))
                (losses["loss"] / cfg.grad_accum).backward()
            sums += torch.stack([losses[n].detach().float() for n in LOSSES]) / cfg.grad_accum
        grad_norm = nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None:
            self.ema.update_parameters(self.policy)
        self.step += 1
        return torch.cat([sums, grad_norm.detach().float().reshape(1)])

    @torch.no_grad()
    def validate(self) -> Optional[dict]:
        """Mean losses over the val split (fixed batches and noise); rank 0 only."""
        policy = self.ema.module if self.ema is not None else self.policy
        policy.eval()
        sums, n = torch.zeros(3, device=self.device), 0
        pin = self.device.type == "cuda"
        for b, batch in enumerate(eval_batches(self.index, self.cfg.batch_size, self.cfg.val_batches,
                                               self.cfg.workers, pin)):
            with self._autocast():
                losses = policy.compute_loss(self._to_device(batch), self._generator(self.cfg.seed, b, 0, VAL_STREAM))
            sums += torch.stack([losses[k].float() for k in LOSSES])
            n += 1
        return {f"val_{k}": v for k, v in zip(LOSSES, (sums / n).tolist())} if n else None

    # ---- the loop ---------------------------------------------------------------------------------------
    def _stop_requested(self, interrupt: DeferredInterrupt) -> bool:
        """Whether any rank was interrupted. One process stops after this step. Ranks must stop after the same
        step, or DDP would wait forever; they agree at log steps only, so a step costs no extra GPU sync."""
        if self.dist.world == 1:
            return interrupt.requested
        if self.step % self.cfg.log_every and self.step < self.total_steps:
            return False
        flag = torch.tensor([float(interrupt.requested)], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def _stop(self, last: Optional[Path]) -> None:
        """After an interrupt: a checkpoint of this very step (unless just saved), then KeyboardInterrupt,
        which the CLI turns into the command that resumes."""
        if self.dist.main:
            saved = last if last is not None and last.name.endswith(f"{self.step:08d}") else self._save()
            print(f"[train] interrupted at step {self.step}/{self.total_steps}: saved {saved}; --resume continues "
                  f"exactly from it", flush=True)
        if self.dist.world > 1:
            dist.barrier()
            dist.destroy_process_group()
        raise KeyboardInterrupt

    def _start_run(self) -> MetricsLog:
        """Rank 0: the run folder with its config, the metrics log (trimmed to the step resumed from), the plan."""
        cfg = self.cfg
        cfg.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(cfg.out / TRAIN_CONFIG, cfg.to_dict())
        print(self.plan(), flush=True)
        if not len(self.index.windows("val")):
            print("[train] the caches' val split has no windows: no validation loss will be logged (build the "
                  "cache with a larger --val-fraction to have one)", flush=True)
        return MetricsLog(cfg.out, resume_step=self.step)

    def _metrics(self, since: list[torch.Tensor], elapsed: float, epoch: int, validate: bool) -> dict:
        """The log row of the steps since the last one, averaged over ranks; validation losses when due."""
        mean = torch.stack(since).mean(0)
        if self.dist.world > 1:
            dist.all_reduce(mean)
            mean /= self.dist.world
        row = {"step": self.step, "epoch": epoch, **dict(zip(LOSSES, mean[:3].tolist())),
               "grad_norm": mean[3].item(), "lr": self.scheduler.get_last_lr()[0],
               "samples_per_s": len(since) * self.global_batch / elapsed, **self.grad_shares}
        if self.dist.main and validate:
            row |= self.validate() or {}
        return row

    def run(self) -> Path:
        cfg, main = self.cfg, self.dist.main
        log = self._start_run() if main else None
        bar = progress(total=self.total_steps, initial=self.step, desc="train", unit="step", disable=not main,
                       dynamic_ncols=True)
        pin = self.device.type == "cuda"
        preload = self.preload  # read before the clock starts: it is no step's time
        batches, since, t0, last = None, [], time.perf_counter(), None
        stopped = False
        with DeferredInterrupt() as interrupt:
            while self.step < self.total_steps and not stopped:
                epoch, position = divmod(self.step, self.steps_per_epoch)
                if batches is None or position == 0:
                    batches = micro_batches(self.order, epoch, position * cfg.grad_accum, cfg.workers, pin, preload,
                                            self.device)
                since.append(self.train_step(batches))
                bar.update(1)
                done = self.step == self.total_steps
                val = self.step % cfg.val_every == 0 or done
                if self.step % cfg.log_every == 0 or val:
                    row = self._metrics(since, time.perf_counter() - t0, epoch, validate=val)
                    if main:
                        log.write(row)
                        bar.set_postfix(loss=f"{row['loss']:.4f}", act=f"{row['loss_action']:.4f}",
                                        rgb=f"{row['loss_rgb']:.4f}", lr=f"{row['lr']:.2e}",
                                        sps=f"{row['samples_per_s']:.1f}")
                    since, t0 = [], time.perf_counter()
                if main and (self.step % cfg.save_every == 0 or done):
                    last = self._save()
                    t0 = time.perf_counter()  # checkpoint time is not training throughput
                stopped = self._stop_requested(interrupt)
        bar.close()
        if main:
            log.close()
        if stopped and self.step < self.total_steps:
            self._stop(last)
        if main:
            print(f"[train] done: {last or latest_checkpoint(cfg.out)}", flush=True)
        if self.dist.world > 1:
            dist.barrier()
            dist.destroy_process_group()
        return last or latest_checkpoint(cfg.out)


def train(cfg: TrainConfig) -> Path:
    """Train (or resume) and return the last checkpoint directory."""
    return Trainer(cfg).run()
