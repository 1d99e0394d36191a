"""Policy checkpoints: `model.safetensors` (weights and normalization buffers) + `config.json` (config, stats).

Nothing is unpickled on load. Each file is written to a temporary name and renamed into place, so a crash
never leaves a half-written file under the real name.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional, Union

from safetensors.torch import load_file, save_file

from common.errors import UserError
from common.files import atomic_write, atomic_write_json

from .config import WorldDiTConfig
from .policy import WorldDiTPolicy

FORMAT, VERSION = "worlddit-policy", 1
WEIGHTS, CONFIG = "model.safetensors", "config.json"
# A run folder keeps its checkpoints in RUN/checkpoints/step_N; `last` links to the newest.
CHECKPOINTS, LAST, STEP_PREFIX = "checkpoints", "last", "step_"


class CheckpointFormatError(UserError, ValueError):
    """A folder that is not a policy checkpoint of this code's format."""


def resolve_checkpoint(path: Union[str, Path]) -> Path:
    """A checkpoint folder as given, or a run folder's (or its checkpoints/ folder's) newest checkpoint: the one
    `last` links to, or the newest complete step_N where that link is missing or dangling."""
    path = Path(path)
    for candidate in (path, path / LAST, path / CHECKPOINTS / LAST):
        if (candidate / CONFIG).is_file():
            return candidate
    for folder in (path / CHECKPOINTS, path):
        steps = sorted(p for p in folder.glob(f"{STEP_PREFIX}*") if (p / CONFIG).is_file())
        if steps:
            return steps[-1]
    raise CheckpointFormatError(f"{path}: neither a policy checkpoint ({CONFIG} missing) nor a run folder with "
                                f"{CHECKPOINTS}/{STEP_PREFIX}N; pass RUN, RUN/{CHECKPOINTS}/{LAST} or "
                                f"RUN/{CHECKPOINTS}/{STEP_PREFIX}N")


def save_policy(policy: WorldDiTPolicy, directory: Union[str, Path], extra: Optional[dict[str, Any]] = None) -> None:
    """Writes the checkpoint; `extra` (JSON-able, e.g. step, epoch, cache manifest info) goes into config.json."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "version": VERSION, "model": policy.config.to_dict(), "stats": policy.stats,
            **(extra or {})}
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    atomic_write(directory / WEIGHTS, lambda tmp: save_file(tensors, str(tmp), metadata={"format": FORMAT}))
    atomic_write_json(directory / CONFIG, meta)


def load_policy(directory: Union[str, Path], device: str = "cpu") -> tuple[WorldDiTPolicy, dict[str, Any]]:
    """-> (policy in eval mode on `device`, the config.json contents)."""
    directory = Path(directory)
    meta = json.loads((directory / CONFIG).read_text())
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise CheckpointFormatError(f"{directory / CONFIG}: format {meta.get('format')!r} version "
                                    f"{meta.get('version')!r}; this code reads {FORMAT!r} version {VERSION}")
    policy = WorldDiTPolicy(WorldDiTConfig.from_dict(meta["model"]), meta["stats"])
    policy.load_state_dict(load_file(str(directory / WEIGHTS), device="cpu"))
    return policy.to(device).eval(), meta
