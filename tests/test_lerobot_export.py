"""`worlddit export-lerobot`: the folder a LeRobot plugin loads, checked here without LeRobot (the plugin's own
tests, integrations/lerobot/tests, load it through LeRobot)."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from cli import app
from evaluation.export_lerobot import (
    CONFIG, IMAGE_ENCODER, POLICY_PREFIX, POSTPROCESSOR, PREPROCESSOR, TEXT_ENCODER, WEIGHTS, load_folder_encoders,
)
from simulator import list_tasks

runner = CliRunner()


def tiny_checkpoint(root, encoders: dict, instructions: dict[str, str]):
    """A random tiny policy (its actions depend on the observations) saved by stage two's writer, naming the tiny
    encoders and a task -> instruction table."""
    from model.config import WorldDiTConfig
    from model.io import save_policy
    from model.policy import WorldDiTPolicy
    from pipeline.encoders import load_image_encoder, load_text_encoder
    from pipeline.tiny_encoders import TINY_VIT

    image, text = load_image_encoder(TINY_VIT, weights=encoders["image"]), load_text_encoder(str(encoders["text"]))

    def stats(dim, std):
        return {"mean": [0.1] * dim, "std": [std] * dim, "min": [-1.0] * dim, "max": [1.0] * dim}

    torch.manual_seed(0)
    policy = WorldDiTPolicy(WorldDiTConfig.tiny(token_dim=image.token_dim, text_dim=text.dim),
                            {"action": stats(7, 0.3), "state_ee": stats(6, 1.0), "state_gripper": stats(2, 0.04)})
    with torch.no_grad():  # random everywhere, the zero-initialized output layers too: actions follow every input
        for param in policy.parameters():
            param.normal_(0.0, 0.1)
    identity = {"image": image.identity, "text": text.identity, "compute_dtype": "float32"}
    save_policy(policy, root, extra={"encoders": identity, "step": 3, "cache": {"instructions": instructions}})
    return root


@pytest.fixture(scope="module")
def exported(tiny_encoders, tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    task = list_tasks("libero_spatial")[0]
    ckpt = tiny_checkpoint(root / "ckpt", tiny_encoders, {task.name: "the words it was trained with"})
    result = runner.invoke(app, ["export-lerobot", str(ckpt), "--out", str(root / "lerobot")])
    assert result.exit_code == 0, result.output
    return ckpt, root / "lerobot", task


def test_the_folder_holds_config_weights_encoders_and_processors(exported):
    ckpt, out, task = exported
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [CONFIG, WEIGHTS, IMAGE_ENCODER, TEXT_ENCODER, f"{PREPROCESSOR}.json", f"{POSTPROCESSOR}.json"])
    config = json.loads((out / CONFIG).read_text())
    native = json.loads((ckpt / CONFIG).read_text())
    assert config["type"] == "worlddit"
    assert config["network"] == native["model"] and config["stats"] == native["stats"]
    assert set(config["input_features"]) == {"observation.images.image", "observation.images.image2",
                                             "observation.state"}
    assert config["output_features"] == {"action": {"type": "ACTION", "shape": [7]}}
    assert config["instructions"] == {task.language: "the words it was trained with"}
    assert config["source"]["step"] == 3 and config["source"]["weights_sha256"].startswith("sha256:")
    for name in (PREPROCESSOR, POSTPROCESSOR):
        assert json.loads((out / f"{name}.json").read_text())["name"] == name


def test_weights_round_trip_under_the_plugins_prefix(exported):
    ckpt, out, _ = exported
    native, got = load_file(str(ckpt / WEIGHTS)), load_file(str(out / WEIGHTS))
    assert set(got) == {POLICY_PREFIX + k for k in native}
    for key, tensor in native.items():
        assert torch.equal(got[POLICY_PREFIX + key], tensor), key


def test_the_folders_encoders_are_the_recorded_ones(exported):
    ckpt, out, _ = exported
    recorded = json.loads((ckpt / CONFIG).read_text())["encoders"]
    identity = json.loads((out / CONFIG).read_text())["encoders"]
    assert identity["image"]["file"] == IMAGE_ENCODER and identity["text"]["name"] == TEXT_ENCODER  # relative
    image, text = load_folder_encoders(out, identity, "cpu")
    assert image.identity["checksum"] == recorded["image"]["checksum"]
    assert text.identity["checksum"] == recorded["text"]["checksum"]


def test_an_occupied_out_folder_is_refused(exported, tmp_path):
    ckpt, _, _ = exported
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    result = runner.invoke(app, ["export-lerobot", str(ckpt), "--out", str(tmp_path / "taken")])
    assert result.exit_code == 1 and "worlddit: error:" in result.output and "choose another --out" in result.output
    assert [p.name for p in (tmp_path / "taken").iterdir()] == ["notes.txt"]
