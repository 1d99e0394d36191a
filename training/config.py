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
from model.config import WorldDiTConfig

SHUFFLE_MODES = ("window", "episode")
PRELOAD_MODES = ("none", "host", "device", "auto")
# What trains the network: "world", the action and the future-RGB flow-matching losses (the paper's); or
# "action-only", the RGB loss weighted 0 (the ablation of the world objective: the RGB tokens and head are still
# built, initialized as in "world" and their loss logged, but no gradient reaches them or comes from them).
OBJECTIVES = ("world", "action-only")
STATS_SOURCES = ("caches", "init")


@dataclass
class NetworkSettings:
    """The network a run trains: a preset of model.config.PRESETS and the WorldDiTConfig fields a run chooses
    (the encoder widths come from the cache, the rest from the preset). With --init the checkpoint's network is
    kept: C, H and the RGB patches must agree with it, the loss and regularizer settings replace its own."""
    preset: str = "tiny"                           # network preset (model.config.PRESETS)
    context_steps: int = CONTEXT_STEPS             # C: observation steps per window (common/window.py)
    horizon: int = HORIZON                         # H: action chunk length (common/window.py)
    w_action: float = WorldDiTConfig.w_action      # weight of the action flow-matching loss
    w_rgb: float = WorldDiTConfig.w_rgb            # weight of the RGB (world) flow-matching loss
    loss_reduction: str = WorldDiTConfig.loss_reduction  # model.config.LOSS_REDUCTIONS: mean | the paper's norms
    state_noise: float = WorldDiTConfig.state_noise  # std of noise on the standardized state inputs
    rgb_patches: Optional[int] = None              # RGB patches per camera predicted, of the cached 64 (None: all)
    objective: str = "world"                       # OBJECTIVES: world | action-only (w_rgb taken as 0)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"objective {self.objective!r}: choose from {OBJECTIVES}")

    def overrides(self) -> dict[str, Any]:
        """The WorldDiTConfig fields these settings fix, on top of the preset's."""
        chosen = {f.name: getattr(self, f.name) for f in fields(self)
                  if f.name not in ("preset", "rgb_patches", "objective")}
        if self.rgb_patches is not None:
            chosen["rgb_patches_per_camera"] = self.rgb_patches
        if self.objective == "action-only":
            chosen["w_rgb"] = 0.0
        return chosen


# The network's settings as flat TrainConfig keys (key -> NetworkSettings field). Run records may hold this flat
# form: from_dict moves the keys into `network`, so such runs still resume. preset() and the CLI take them as
# flat overrides too (--context-steps, --state-noise, ...).
FLAT_NETWORK_KEYS = {"model": "preset", "context_steps": "context_steps", "horizon": "horizon",
                     "w_action": "w_action", "w_rgb": "w_rgb", "loss_reduction": "loss_reduction",
                     "state_noise": "state_noise", "rgb_patches": "rgb_patches", "objective": "objective"}


@dataclass
class TrainConfig:
    caches: list[Path] = field(default_factory=list)
    out: Path = Path("runs/train")
    network: NetworkSettings = field(default_factory=NetworkSettings)  # the network and its loss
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
    # windows (their C and H are the network's)
    pad_start: bool = False               # also the C - 1 windows per episode with the evaluator's padded contexts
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
        """A preset with overrides; overrides that are None keep the preset's value. The network's settings
        may be given flat (FLAT_NETWORK_KEYS: context_steps=2, model="demo", ...)."""
        if name not in PRESETS:
            raise ConfigError(f"unknown training preset {name!r}; choose from {sorted(PRESETS)}")
        given = {k: v for k, v in overrides.items() if v is not None}
        network = {FLAT_NETWORK_KEYS[k]: given.pop(k) for k in list(given) if k in FLAT_NETWORK_KEYS}
        cfg = replace(PRESETS[name], **given)
        return replace(cfg, network=replace(cfg.network, **network))  # a copy: the preset's own stays as it is

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self), default=str))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        """The config a run recorded, nested or in the flat form (FLAT_NETWORK_KEYS); a field this code
        does not know means another version wrote it."""
        data = dict(data)
        flat = {FLAT_NETWORK_KEYS[k]: data.pop(k) for k in list(data) if k in FLAT_NETWORK_KEYS}
        if flat and "network" in data:
            raise ConfigError(f"TrainConfig with both 'network' and flat network fields {sorted(flat)}: written by "
                              f"another version of this code")
        network = data.pop("network", flat)
        unknown = sorted(set(data) - {f.name for f in fields(cls)}) + sorted(
            f"network.{k}" for k in set(network) - {f.name for f in fields(NetworkSettings)})
        if unknown:
            raise ConfigError(f"unknown TrainConfig fields {unknown}: written by another version of this code")
        return cls(network=NetworkSettings(**network), **data)


# Fields that fix the data order and optimization trajectory: a resumed run must agree on them to be exact.
# (global_batch is not one: the recorded grad_accum, batch_size and world size already fix the batch of a step.)
# Nested ones are named by their path (operator.attrgetter).
RESUME_FIELDS = ("network.preset", "stats", "batch_size", "grad_accum", "lr", "weight_decay", "betas",
                 "warmup_epochs", "warmup_steps", "min_lr_ratio", "max_grad_norm", "ema_decay", "network.w_action",
                 "network.w_rgb", "network.loss_reduction", "network.state_noise", "network.context_steps",
                 "network.horizon", "pad_start", "network.rgb_patches", "network.objective", "shuffle",
                 "shuffle_episodes", "seed", "epochs", "max_steps")

PRESETS = {
    "tiny": TrainConfig(network=NetworkSettings(preset="tiny"), epochs=4, batch_size=4, lr=1e-3, warmup_steps=2,
                        workers=0, log_every=1, val_every=20, save_every=20, val_batches=4),
    # The CPU demo (make demo): one task's scripted demonstrations, 12000 steps of the demo network on two cores.
    # State noise: without it a policy trained on this few demonstrations can imitate from the eef state alone.
    "demo": TrainConfig(network=NetworkSettings(preset="demo", state_noise=0.5), max_steps=12000, batch_size=32,
                        lr=1e-3, warmup_steps=2, workers=0, log_every=50, val_every=500, save_every=1000,
                        val_batches=4),
    # The paper's 40 x 2 x 8 GPUs and 32 x 2 x 8 GPUs: on fewer GPUs the accumulation grows, the lr stays.
    # Start-padded windows: the evaluator's first contexts ([f0, f0, f0], ...) are ones training has seen.
    "paper": TrainConfig(network=NetworkSettings(preset="paper"), epochs=30, batch_size=40, global_batch=640,
                         lr=1e-4, warmup_epochs=1.0, pad_start=True, workers=8, log_every=20, val_every=2000,
                         save_every=2000),
    # Fine-tuning length and warmup are not given by the paper: 20 epochs with a 1-epoch warmup is our choice.
    "paper-finetune": TrainConfig(network=NetworkSettings(preset="paper", w_action=0.1, w_rgb=0.001),
                                  epochs=20, batch_size=32, global_batch=512, lr=1e-4, warmup_epochs=1.0,
                                  pad_start=True, bf16=True, workers=8, log_every=20, val_every=1000,
                                  save_every=1000),
}
