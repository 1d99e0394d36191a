"""`worlddit export-lerobot`: a policy checkpoint as a folder LeRobot loads (`--policy.path=DIR`) with the
`lerobot_policy_worlddit` plugin (integrations/lerobot), self-contained: nothing outside it is read.

    DIR/config.json                  LeRobot's policy config: "type": "worlddit", the features of LeRobot's
                                     LIBERO environment, the network config, statistics and encoders
    DIR/model.safetensors            the policy's weights, as the plugin's `model.` submodule
    DIR/image_encoder.safetensors    the frozen image encoder (timm layout)
    DIR/text_encoder/                the frozen text encoder and its tokenizer (save_pretrained)
    DIR/policy_preprocessor.json     LeRobot's processor pipelines (rename, batch, device; device to cpu):
    DIR/policy_postprocessor.json    the policy normalizes with the statistics in its weights

The encoders are loaded and checked against the checksums the checkpoint recorded before they are written,
and the written copies are checked again, so the folder's encoders are the ones the policy was trained with.
This module imports nothing of LeRobot: the plugin imports its names, so both sides agree on one layout.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from common.errors import ConfigError, UserError
from common.files import atomic_write_json, sha256_file
from simulator.protocol import CAMERA_SIZE, ENSEMBLE_K, SUITES

POLICY_TYPE = "worlddit"
CONFIG, WEIGHTS = "config.json", "model.safetensors"
IMAGE_ENCODER, TEXT_ENCODER = "image_encoder.safetensors", "text_encoder"
PREPROCESSOR, POSTPROCESSOR = "policy_preprocessor", "policy_postprocessor"  # LeRobot's default pipeline names
POLICY_PREFIX = "model."  # the plugin holds this project's policy as its `model` submodule

# LeRobot's LIBERO environment after its LiberoProcessorStep: upright frames (it rotates the renders by 180
# degrees), and the 8-value state eef position (3) || axis-angle (3) || finger positions (2).
PRIMARY_IMAGE_KEY, WRIST_IMAGE_KEY = "observation.images.image", "observation.images.image2"
STATE_KEY, ACTION_KEY = "observation.state", "action"
LEROBOT_IMAGE_CONVENTION = "opencv"
STATE_SLICES = {"ee": (0, 6), "gripper": (6, 8)}  # observation.state columns of this project's state parts
ACTION_DIM = 7


class ExportError(UserError, RuntimeError):
    """The export cannot be written as asked (an occupied output folder, encoders that do not round-trip)."""


@dataclass
class ExportConfig:
    """`worlddit export-lerobot`: which checkpoint, where to."""

    checkpoint: Path  # a policy checkpoint folder (the CLI also takes a run folder)
    out: Path  # the folder to create; must not exist, or be empty
    image_weights: Optional[Path] = None  # where the checkpoint's image-encoder weights file is now, if moved
    text_encoder: Optional[str] = None  # where its text encoder (save_pretrained dir) is now, if moved


def export_lerobot(config: ExportConfig) -> Path:
    """Write the folder (under a temporary name, renamed into place when complete); returns it."""
    from model.io import load_policy

    out = Path(config.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out} exists and is not an empty folder; choose another --out")
    policy, meta = load_policy(config.checkpoint, "cpu")
    if "encoders" not in meta:
        raise ConfigError(f"{config.checkpoint}: its config.json names no frozen encoders ('encoders'); save it "
                          f"with stage two")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        encoders = _write_encoders(tmp, meta["encoders"], config.image_weights, config.text_encoder)
        _write_weights(tmp / WEIGHTS, policy)
        atomic_write_json(tmp / CONFIG, lerobot_config(policy, meta, encoders, config.checkpoint))
        for name, steps in processor_pipelines().items():
            atomic_write_json(tmp / f"{name}.json", {"name": name, "steps": steps})
        if out.exists():
            out.rmdir()  # empty, checked above
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _write_weights(path: Path, policy) -> None:
    from safetensors.torch import save_file

    tensors = {POLICY_PREFIX + k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    save_file(tensors, str(path), metadata={"format": "pt"})


def _write_encoders(folder: Path, identity: dict, image_weights: Optional[Path], text_encoder: Optional[str]) -> dict:
    """Load the recorded encoders (checksums checked), write them into `folder`, load the copies back (checked
    again); returns the encoders' identity as the folder holds them (relative names, the recorded checksums)."""
    from safetensors.torch import save_file

    from pipeline.encoders import load_encoders

    image, text = load_encoders(identity, "cpu", "float32", image_weights, text_encoder)
    save_file({k: v.contiguous() for k, v in image.model.state_dict().items()}, str(folder / IMAGE_ENCODER))
    text.model.save_pretrained(folder / TEXT_ENCODER)
    text.tokenizer.save_pretrained(folder / TEXT_ENCODER)
    exported = {**identity,
                "image": {**identity["image"], "source": "file", "file": IMAGE_ENCODER},
                "text": {**identity["text"], "source": "dir", "name": TEXT_ENCODER}}
    try:
        load_folder_encoders(folder, exported, "cpu")
    except UserError as e:
        raise ExportError(f"the written encoders do not load back as the recorded ones: {e}") from e
    return exported


def load_folder_encoders(folder: Path, identity: dict, device, dtype: Optional[str] = None):
    """The encoders of an exported folder, checked against `identity`'s checksums -> (image, text)."""
    from pipeline.encoders import load_encoders

    folder = Path(folder)
    return load_encoders(identity, device, dtype or identity.get("compute_dtype", "auto"),
                         image_weights=folder / identity["image"]["file"],
                         text_encoder=str(folder / identity["text"]["name"]))


def trained_instructions(meta: dict) -> dict[str, str]:
    """{LIBERO's task.language: the instruction the task's training data gave it}: LeRobot's LIBERO environment
    names a task by its `task.language`, so the plugin instructs the policy as `worlddit eval` does (which looks
    the same table up by task name)."""
    from model.io import training_instructions
    from simulator import list_tasks

    by_name = training_instructions(meta)
    table = {}
    if by_name:
        for suite in SUITES:
            table.update({t.language: by_name[t.name] for t in list_tasks(suite) if t.name in by_name})
    return table


def lerobot_config(policy, meta: dict, encoders: dict, checkpoint: Path) -> dict:
    """LeRobot's config.json of the plugin's `WorldDiTConfig`: the base fields LeRobot writes, then the plugin's."""
    feature = {"type": "VISUAL", "shape": [3, CAMERA_SIZE, CAMERA_SIZE]}
    return {
        "type": POLICY_TYPE,
        "n_obs_steps": 1,
        "input_features": {PRIMARY_IMAGE_KEY: feature, WRIST_IMAGE_KEY: dict(feature),
                           STATE_KEY: {"type": "STATE", "shape": [8]}},
        "output_features": {ACTION_KEY: {"type": "ACTION", "shape": [ACTION_DIM]}},
        "device": None, "use_amp": False, "use_peft": False, "push_to_hub": False, "repo_id": None,
        "private": None, "tags": None, "license": None, "pretrained_path": None, "pretrained_revision": None,
        "network": policy.config.to_dict(),
        "stats": policy.stats,
        "encoders": encoders,
        "instructions": trained_instructions(meta),
        "ensemble_k": ENSEMBLE_K,
        "seed": 0,
        "suite": None,
        "image_convention": LEROBOT_IMAGE_CONVENTION,
        "primary_image_key": PRIMARY_IMAGE_KEY,
        "wrist_image_key": WRIST_IMAGE_KEY,
        "state_key": STATE_KEY,
        "source": {"checkpoint": str(Path(checkpoint).resolve()), "weights_sha256": sha256_file(
            Path(checkpoint) / WEIGHTS), **{k: meta[k] for k in ("step", "epoch") if k in meta}},
    }


def processor_pipelines() -> dict[str, list[dict]]:
    """The steps of LeRobot's policy pipelines as its `save_pretrained` writes them: no normalizer (the policy
    owns normalization); `device` is overridden by lerobot-eval with the policy's device."""
    return {
        PREPROCESSOR: [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
        ],
        POSTPROCESSOR: [
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
        ],
    }


def read_config(folder: Path) -> dict:
    return json.loads((Path(folder) / CONFIG).read_text())
