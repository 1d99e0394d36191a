"""Policy checkpoints: `model.safetensors` (weights and normalization buffers) + `config.json` (config, stats).

Nothing is unpickled on load. Each file is written to a temporary name and renamed into place, so a crash
never leaves a half-written file under the real name.

A checkpoint may come from anyone, so `load_policy` checks config.json before using it: JSON, the format, every
network setting's type, the statistics' values; then the network is built on the meta device and its tensors'
shapes compared with the weights file's header, so a config declaring a huge network is refused before any
memory is allocated for it. Each refusal is one line naming the file and the key.
"""

from __future__ import annotations

import json
import math
import typing
from dataclasses import fields
from pathlib import Path
from typing import Any, Optional, Union

import torch
from safetensors import safe_open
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
    atomic_write_json(directory / CONFIG, meta, finite=True)


def read_config(directory: Path) -> dict[str, Any]:
    """config.json of a checkpoint, checked: JSON, this format, the network settings' types, the statistics."""
    path = Path(directory) / CONFIG
    try:
        meta = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise CheckpointFormatError(f"{path}: missing; not a policy checkpoint") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointFormatError(f"{path}: not readable as JSON ({e}); the checkpoint is damaged") from None
    if not isinstance(meta, dict):
        raise CheckpointFormatError(f"{path}: a JSON {type(meta).__name__}, expected an object")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise CheckpointFormatError(f"{path}: format {meta.get('format')!r} version {meta.get('version')!r}; "
                                    f"this code reads {FORMAT!r} version {VERSION}")
    _check_model(meta.get("model"), path)
    _check_stats(meta.get("stats"), path)
    for key in ("encoders", "cache"):
        if not isinstance(meta.get(key, {}), dict):
            raise CheckpointFormatError(f"{path}: {key} is {meta[key]!r}, expected an object")
    return meta


def training_instructions(meta: dict[str, Any]) -> dict[str, str]:
    """{task name: the instruction its training data gave it}, the table a checkpoint's config records (empty in
    a checkpoint without one)."""
    return meta.get("cache", {}).get("instructions", {})


def _check_model(model, path: Path) -> None:
    """Every key a WorldDiTConfig field, every value of the field's type (JSON has no int/float distinction
    for whole floats, so a float field takes an integer too)."""
    if not isinstance(model, dict):
        raise CheckpointFormatError(f"{path}: model is {model!r}, expected an object of network settings")
    hints = typing.get_type_hints(WorldDiTConfig)
    for f in fields(WorldDiTConfig):
        if f.name not in model:
            continue
        value, kind = model[f.name], hints[f.name]
        ok = isinstance(value, kind) and (kind is bool or not isinstance(value, bool))
        if kind is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if kind is int:
            ok = ok and value >= 0
        if not ok:
            raise CheckpointFormatError(f"{path}: model.{f.name} is {value!r}, expected a "
                                        f"{'non-negative ' if kind is int else ''}{kind.__name__}")


def _check_stats(stats, path: Path) -> None:
    from .policy import NORMALIZED

    for name in NORMALIZED:
        entry = stats.get(name) if isinstance(stats, dict) else None
        for part in ("mean", "std"):
            values = entry.get(part) if isinstance(entry, dict) else None
            if not (isinstance(values, list) and values and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in values)):
                raise CheckpointFormatError(f"{path}: stats.{name}.{part} is {str(values)[:80]}, expected a list of "
                                            f"finite numbers")


def _weights_shapes(path: Path) -> dict[str, tuple]:
    """name -> shape of every tensor in a safetensors file, from its header alone."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except FileNotFoundError:
        raise CheckpointFormatError(f"{path}: missing; the checkpoint is incomplete") from None
    except Exception as e:  # safetensors' errors for a file that is none (a bad header, a short file)
        raise CheckpointFormatError(f"{path}: not a safetensors file ({type(e).__name__}: {str(e)[:200]})") from None


def _build(meta: dict, directory: Path, device) -> WorldDiTPolicy:
    try:
        with torch.device(device):
            return WorldDiTPolicy(WorldDiTConfig.from_dict(meta["model"]), meta["stats"])
    except (ValueError, TypeError, KeyError, RuntimeError, ZeroDivisionError) as e:
        raise CheckpointFormatError(f"{directory / CONFIG}: its network settings do not build a network "
                                    f"({type(e).__name__}: {str(e)[:200]})") from None


def load_policy(directory: Union[str, Path], device: str = "cpu") -> tuple[WorldDiTPolicy, dict[str, Any]]:
    """-> (policy in eval mode on `device`, the config.json contents)."""
    directory = Path(directory)
    meta = read_config(directory)
    expected = {k: tuple(v.shape) for k, v in _build(meta, directory, "meta").state_dict().items()}
    found = _weights_shapes(directory / WEIGHTS)
    if found != expected:
        diff = sorted(set(found) ^ set(expected)) or [k for k in expected if found[k] != expected[k]]
        raise CheckpointFormatError(f"{directory / WEIGHTS}: its tensors do not fit the network of {CONFIG} "
                                    f"(first difference: {diff[0]!r}); refused before building it")
    policy = _build(meta, directory, "cpu")
    policy.load_state_dict(load_file(str(directory / WEIGHTS), device="cpu"))
    return policy.to(device).eval(), meta
