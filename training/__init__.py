"""Stage two: trains the policy's trainable modules from one or more caches (dataset and loader over the
cache, data order, AdamW + warmup/cosine, DDP, bf16, accumulation, EMA, checkpoints with exact resume).
Uses `cache_schemas` and `model` only."""

from training.config import PRESETS, TrainConfig
from training.trainer import Trainer, train

__all__ = ["PRESETS", "TrainConfig", "Trainer", "train"]
