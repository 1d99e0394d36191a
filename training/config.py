"""The typed training configuration and its presets (`tiny`, `paper`, `paper-finetune`).

DESIGN.md, "Training (paper settings)": pretrain on libero_90 for 30 epochs, per-GPU batch 40 x accumulation 2,
lr 1e-4, cosine, 1 warmup epoch; fine-tune with 32 x 2 per GPU, lr 1e-4, bf16, loss weights 0.1 / 0.001.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Optional

SHUFFLE_MODES = ("window", "episode")


@dataclass
class TrainConfig:
    caches: list[Path] = field(default_factory=list)
    out: Path = Path("runs/train")
    model: str = "tiny"                   # network preset (model.config.PRESETS); widths come from the cache
    init: Optional[Path] = None           # checkpoint to fine-tune from: weights only
    resume: bool = False                  # continue from the newest checkpoint in out/checkpoints
    # length: epochs, or max_steps (optimizer steps) when set
    epochs: float = 1.0
    max_steps: Optional[int] = None
    # optimization (batch_size is per rank and micro-batch; global batch = batch_size * grad_accum * world)
    batch_size: int = 8
    grad_accum: int = 1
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
    state_noise: float = 0.0              # std of noise on the standardized state inputs (model.config)
    context_steps: int = 3
    horizon: int = 7
    rgb_patches: Optional[int] = None     # RGB patches per camera predicted, a sub-grid of the cached 64 (None: all)
    # data
    shuffle: str = "window"               # window: global permutation; episode: episode-local buffer
    shuffle_episodes: int = 16            # episodes per buffer in episode mode
    workers: int = 4                      # loader threads per rank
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
            raise ValueError(f"shuffle {self.shuffle!r}: choose from {SHUFFLE_MODES}")
        for name in ("batch_size", "grad_accum", "log_every", "val_every", "save_every", "keep", "shuffle_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "TrainConfig":
        """A preset with overrides; overrides that are None keep the preset's value."""
        if name not in PRESETS:
            raise ValueError(f"unknown training preset {name!r}; choose from {sorted(PRESETS)}")
        return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self), default=str))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


# Fields that fix the data order and optimization trajectory: a resumed run must agree on them to be exact.
RESUME_FIELDS = ("model", "batch_size", "grad_accum", "lr", "weight_decay", "betas", "warmup_epochs",
                 "warmup_steps", "min_lr_ratio", "max_grad_norm", "ema_decay", "w_action", "w_rgb",
                 "state_noise", "context_steps", "horizon", "rgb_patches", "shuffle", "shuffle_episodes", "seed",
                 "epochs", "max_steps")

PRESETS = {
    "tiny": TrainConfig(model="tiny", epochs=4, batch_size=4, lr=1e-3, warmup_steps=2, workers=0, log_every=1,
                        val_every=20, save_every=20, val_batches=4),
    # The CPU demo (make demo): one task's scripted demonstrations, 12000 steps of the demo network on two cores.
    # State noise: without it the policy imitated from the eef state alone and failed on new init states.
    "demo": TrainConfig(model="demo", max_steps=12000, batch_size=32, lr=1e-3, warmup_steps=2, workers=0,
                        state_noise=0.5, log_every=50, val_every=500, save_every=1000, val_batches=4),
    "paper": TrainConfig(model="paper", epochs=30, batch_size=40, grad_accum=2, lr=1e-4, warmup_epochs=1.0,
                         workers=8, log_every=20, val_every=2000, save_every=2000),
    # Fine-tuning length and warmup are not given by the paper: 20 epochs with a 1-epoch warmup is our choice.
    "paper-finetune": TrainConfig(model="paper", epochs=20, batch_size=32, grad_accum=2, lr=1e-4,
                                  warmup_epochs=1.0, bf16=True, w_action=0.1, w_rgb=0.001, workers=8,
                                  log_every=20, val_every=1000, save_every=1000),
}
