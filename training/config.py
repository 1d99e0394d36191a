"""The typed training configuration and its presets (`tiny`, `paper`, `paper-finetune`).

docs/DESIGN.md, "Training (paper settings)": pretrain on libero_90 for 30 epochs, per-GPU batch 40 x accumulation 2,
lr 1e-4, cosine, 1 warmup epoch; fine-tune with 32 x 2 per GPU, lr 1e-4, bf16, loss weights 0.1 / 0.001. The
paper ran 8 GPUs, so its presets state the global batch (640, 512) rather than the accumulation: the
accumulation follows from the micro-batch and the world size, and one GPU trains with the paper's batch and
learning rate (docs/REPRODUCING.md).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Optional

from common.errors import ConfigError
from common.window import CONTEXT_STEPS, HORIZON

SHUFFLE_MODES = ("window", "episode")
PRELOAD_MODES = ("none", "host", "device", "auto")
STATS_SOURCES = ("caches", "init")


@dataclass
class TrainConfig:
    caches: list[Path] = field(default_factory=list)
    out: Path = Path("runs/train")
    model: str = "tiny"                   # network preset (model.config.PRESETS); widths come from the cache
    init: Optional[Path] = None           # checkpoint to fine-tune from: its weights
    stats: str = "caches"                 # normalization statistics with init: the caches' (re-fit) | the init's
    resume: bool = False                  # continue from the newest checkpoint in out/checkpoints
    # length: epochs, or max_steps (optimizer steps) when set
    epochs: float = 1.0
    max_steps: Optional[int] = None
    # optimization: global batch = batch_size (per rank and micro-batch) * grad_accum * world
    batch_size: int = 8
    global_batch: Optional[int] = None    # windows per optimizer step over all ranks; fixes grad_accum (None: free)
    grad_accum: Optional[int] = None      # micro-batches per step; None: global_batch / (batch_size * world), or 1
    lr: float = 1e-4
    weight_decay: float = 1e-4            # not given by the paper; applied to matrices only
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_epochs: float = 0.0
    warmup_steps: Optional[int] = None    # overrides warmup_epochs
    min_lr_ratio: float = 0.0             # cosine decays to lr * min_lr_ratio
    max_grad_norm: float = 1.0
    bf16: Optional[bool] = None           # autocast; None: on for CUDA, off for CPU
    ema_decay: Optional[float] = None
    compile: bool = False
    # loss and window
    w_action: float = 0.1
    w_rgb: float = 0.001
    loss_reduction: str = "mean"          # model.config.LOSS_REDUCTIONS: mean over elements | the paper's norms
    state_noise: float = 0.0              # std of noise on the standardized state inputs (model.config)
    context_steps: int = CONTEXT_STEPS    # C: observation steps per window (common/window.py)
    horizon: int = HORIZON                # H: action chunk length
    pad_start: bool = False               # also the C - 1 windows per episode with the evaluator's padded contexts
    rgb_patches: Optional[int] = None     # RGB patches per camera predicted, a sub-grid of the cached 64 (None: all)
    # data
    shuffle: str = "window"               # window: global permutation; episode: episode-local buffer
    shuffle_episodes: int = 16            # episodes per buffer in episode mode
    workers: int = 4                      # loader threads per rank
    preload: str = "none"                 # none | host | device | auto: the train split in memory (training/loader.py)
    val_batches: Optional[int] = 50       # None: the whole val split
    # bookkeeping
    log_every: int = 10
    val_every: int = 1000
    save_every: int = 1000
    keep: int = 3
    seed: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        self.caches = [Path(c) for c in self.caches]
        self.out = Path(self.out)
        self.init = Path(self.init) if self.init is not None else None
        self.betas = tuple(self.betas)
        if self.shuffle not in SHUFFLE_MODES:
            raise ConfigError(f"shuffle {self.shuffle!r}: choose from {SHUFFLE_MODES}")
        if self.preload not in PRELOAD_MODES:
            raise ConfigError(f"preload {self.preload!r}: choose from {PRELOAD_MODES}")
        if self.stats not in STATS_SOURCES:
            raise ConfigError(f"stats {self.stats!r}: choose from {STATS_SOURCES}")
        if self.stats == "init" and self.init is None:
            raise ConfigError("--stats init keeps the statistics of the --init checkpoint: pass --init too")
        for name in ("batch_size", "global_batch", "grad_accum", "log_every", "val_every", "save_every", "keep",
                     "shuffle_episodes"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")

    def accumulation(self, world: int) -> int:
        """Micro-batches per optimizer step on `world` ranks: what makes the global batch the one asked for."""
        if self.global_batch is None:
            return self.grad_accum or 1
        per_pass = self.batch_size * world
        if self.global_batch % per_pass:
            raise ConfigError(f"global batch {self.global_batch} is not a multiple of micro-batch {self.batch_size} "
                              f"x {world} ranks: change --global-batch or --batch-size")
        accum = self.global_batch // per_pass
        if self.grad_accum not in (None, accum):
            raise ConfigError(f"--grad-accum {self.grad_accum} with micro-batch {self.batch_size} x {world} ranks "
                              f"makes {self.batch_size * self.grad_accum * world}, not the global batch "
                              f"{self.global_batch}: drop --grad-accum or pass --global-batch too")
        return accum

    def for_world(self, world: int) -> "TrainConfig":
        """This config with grad_accum fixed for `world` ranks (what a run records and resumes against)."""
        return replace(self, grad_accum=self.accumulation(world))

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "TrainConfig":
        """A preset with overrides; overrides that are None keep the preset's value."""
        if name not in PRESETS:
            raise ConfigError(f"unknown training preset {name!r}; choose from {sorted(PRESETS)}")
        return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self), default=str))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        """The config a run recorded; a field this code does not know means another version wrote it."""
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise ConfigError(f"unknown TrainConfig fields {unknown}: written by another version of this code")
        return cls(**data)


# Fields that fix the data order and optimization trajectory: a resumed run must agree on them to be exact.
# (global_batch is not one: the recorded grad_accum, batch_size and world size already fix the batch of a step.)
RESUME_FIELDS = ("model", "stats", "batch_size", "grad_accum", "lr", "weight_decay", "betas", "warmup_epochs",
                 "warmup_steps", "min_lr_ratio", "max_grad_norm", "ema_decay", "w_action", "w_rgb", "loss_reduction",
                 "state_noise", "context_steps", "horizon", "pad_start", "rgb_patches", "shuffle", "shuffle_episodes",
                 "seed", "epochs", "max_steps")

PRESETS = {
    "tiny": TrainConfig(model="tiny", epochs=4, batch_size=4, lr=1e-3, warmup_steps=2, workers=0, log_every=1,
                        val_every=20, save_every=20, val_batches=4),
    # The CPU demo (make demo): one task's scripted demonstrations, 12000 steps of the demo network on two cores.
    # State noise: without it a policy trained on this few demonstrations can imitate from the eef state alone.
    "demo": TrainConfig(model="demo", max_steps=12000, batch_size=32, lr=1e-3, warmup_steps=2, workers=0,
                        state_noise=0.5, log_every=50, val_every=500, save_every=1000, val_batches=4),
    # The paper's 40 x 2 x 8 GPUs and 32 x 2 x 8 GPUs: on fewer GPUs the accumulation grows, the lr stays.
    # Start-padded windows: the evaluator's first contexts ([f0, f0, f0], ...) are ones training has seen.
    "paper": TrainConfig(model="paper", epochs=30, batch_size=40, global_batch=640, lr=1e-4, warmup_epochs=1.0,
                         pad_start=True, workers=8, log_every=20, val_every=2000, save_every=2000),
    # Fine-tuning length and warmup are not given by the paper: 20 epochs with a 1-epoch warmup is our choice.
    "paper-finetune": TrainConfig(model="paper", epochs=20, batch_size=32, global_batch=512, lr=1e-4,
                                  warmup_epochs=1.0, pad_start=True, bf16=True, w_action=0.1, w_rgb=0.001,
                                  workers=8, log_every=20, val_every=1000, save_every=1000),
}
