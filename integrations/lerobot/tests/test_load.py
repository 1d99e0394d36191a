"""An exported folder loads through LeRobot's own paths: plugin discovery, `--policy.path` (config, weights,
processors), with the checkpoint's weights and only its encoders."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import draccus
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
from lerobot.policies.factory import make_policy
from safetensors.torch import load_file, save_file

from evaluation.export_lerobot import CONFIG, IMAGE_ENCODER, POSTPROCESSOR, PREPROCESSOR, WEIGHTS
from lerobot_policy_worlddit.configuration_worlddit import WorldDiTConfig
from lerobot_policy_worlddit.modeling_worlddit import WorldDiTPolicy
from lerobot_policy_worlddit.processor_worlddit import make_worlddit_pre_post_processors
from pipeline.encoders import EncoderMismatchError
from simulator.protocol import CAMERA_SIZE


def test_lerobot_discovers_the_plugin_by_its_distribution_name():
    code = ("from lerobot.utils.import_utils import register_third_party_plugins as r; r(); "
            "from lerobot.configs import PreTrainedConfig as C; print('worlddit' in C.get_known_choices())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True"


def test_the_exported_config_is_lerobots_encoding_of_the_plugin_config(exported):
    config = PreTrainedConfig.from_pretrained(exported)
    assert isinstance(config, WorldDiTConfig) and config.type == "worlddit"
    written = json.loads((exported / CONFIG).read_text())
    encoded = draccus.encode(config, PreTrainedConfig)
    assert {k: v for k, v in encoded.items() if k != "device"} == {k: v for k, v in written.items() if k != "device"}
    assert config.chunk_size == 7 and config.n_action_steps == 3


def test_the_exported_processors_are_the_plugins(exported, tmp_path):
    pre, post = make_worlddit_pre_post_processors(PreTrainedConfig.from_pretrained(exported, cli_overrides=[
        "--device=cpu"]))
    for pipeline, name in ((pre, PREPROCESSOR), (post, POSTPROCESSOR)):
        pipeline.save_pretrained(tmp_path)
        written = json.loads((exported / f"{name}.json").read_text())
        assert json.loads((tmp_path / f"{name}.json").read_text()) == written


def test_policy_path_loads_the_checkpoints_weights(exported, checkpoint):
    config = PreTrainedConfig.from_pretrained(exported, cli_overrides=["--device=cpu"])
    config.pretrained_path = exported  # what `lerobot-eval --policy.path=DIR` sets
    env = LiberoEnvConfig(task="libero_spatial", observation_height=CAMERA_SIZE, observation_width=CAMERA_SIZE)
    policy = make_policy(config, env_cfg=env)
    assert isinstance(policy, WorldDiTPolicy) and not policy.training
    native = load_file(str(checkpoint / WEIGHTS))
    loaded = policy.model.state_dict()
    assert loaded.keys() == native.keys()
    assert all(torch.equal(loaded[k], native[k]) for k in native)


def test_encoders_other_than_the_recorded_ones_are_refused(exported, tmp_path):
    folder = tmp_path / "tampered"
    shutil.copytree(exported, folder)
    weights = load_file(str(folder / IMAGE_ENCODER))
    name = sorted(weights)[0]
    weights[name] = weights[name] + 1e-3
    save_file(weights, str(folder / IMAGE_ENCODER))
    with pytest.raises(EncoderMismatchError, match="image encoder"):
        WorldDiTPolicy.from_pretrained(folder, config=PreTrainedConfig.from_pretrained(folder, cli_overrides=[
            "--device=cpu"]))
