"""Training checkpoints: RUN_DIR/checkpoints/step_NNNNNNNN/ holds

  model.safetensors + config.json   the policy (model.io: weights, network config, normalization stats), plus
                                    the train config, step, the cache's encoder identity and schema version
  ema/                              the EMA policy, same format (only with --ema-decay)
  train_state.pt                    optimizer, scheduler, RNG states, step, data position: tensors and plain
                                    containers only, read with torch.load(weights_only=True)

Each checkpoint is written under a temporary name and renamed into place; the last K are kept."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Optional

import torch

from cache_schemas import SCHEMA_VERSION, v2
from common.errors import UserError
from common.files import make_exclusive_dir
from model.io import CHECKPOINTS, LAST, STEP_PREFIX, load_policy, save_policy
from training.data import encoder_key

STATE, EMA = "train_state.pt", "ema"


class CheckpointError(UserError, RuntimeError):
    """A checkpoint that does not fit the caches or run it is used with."""


def checkpoint_dirs(run_dir: Path) -> list[Path]:
    """Complete checkpoints, oldest first (temporary directories start with '.')."""
    root = Path(run_dir) / CHECKPOINTS
    return sorted(root.glob(f"{STEP_PREFIX}*")) if root.is_dir() else []


def latest_checkpoint(run_dir: Path) -> Optional[Path]:
    dirs = checkpoint_dirs(run_dir)
    return dirs[-1] if dirs else None


def save_checkpoint(run_dir: Path, step: int, policy, ema, train_state: dict, meta: dict, keep: int) -> Path:
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{STEP_PREFIX}{step:08d}"
    tmp = root / f".tmp-{final.name}-{os.getpid()}"
    make_exclusive_dir(tmp)  # a link planted at the name is refused, never written through
    save_policy(policy, tmp, meta)
    if ema is not None:
        save_policy(ema.module, tmp / EMA, meta)
    torch.save(train_state, tmp / STATE)
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    link = root / f".{LAST}-{os.getpid()}"
    link.unlink(missing_ok=True)
    link.symlink_to(final.name)
    os.replace(link, root / LAST)
    for old in checkpoint_dirs(run_dir)[:-keep]:
        shutil.rmtree(old)
    return final


def load_train_state(checkpoint: Path) -> dict:
    return torch.load(Path(checkpoint) / STATE, map_location="cpu", weights_only=True)


def load_checked(checkpoint: Path, encoders: dict):
    """load_policy, refusing a checkpoint made from another cache schema version or other frozen encoders."""
    checkpoint = Path(checkpoint)
    if not (checkpoint / "config.json").is_file():
        raise CheckpointError(f"{checkpoint}: not a policy checkpoint (no config.json)")
    policy, meta = load_policy(checkpoint)
    version = meta.get("cache", {}).get("schema_version")
    if version not in v2.POLICY_INPUT_VERSIONS:
        raise CheckpointError(f"{checkpoint} was trained on cache schema version {version}; this code reads "
                              f"version {SCHEMA_VERSION}: its inputs would not mean the same")
    if "encoders" not in meta:
        raise CheckpointError(f"{checkpoint}: its config.json names no frozen encoders ('encoders'); save it with "
                              f"stage two")
    theirs, ours = encoder_key(meta["encoders"]), encoder_key(encoders)
    if theirs != ours:
        diff = [f"{part}.{k}: checkpoint {theirs[part].get(k)!r}, cache {ours[part].get(k)!r}"
                for part in ours for k in ours[part] if theirs[part].get(k) != ours[part].get(k)]
        raise CheckpointError(f"{checkpoint} was trained on tokens of other frozen encoders than the cache's "
                              f"({'; '.join(diff)}); rebuild the cache with the checkpoint's encoders")
    return policy, meta
