"""The three stages together on real simulator data (make demo shortened for CI): scripted
demonstrations recorded in LIBERO, clean expert frames and a tiny MAE encoder pretrained on them, stage one,
a few training steps, one short closed-loop episode. Also the
live-vs-recorded agreement: what stage three builds from a live observation equals what stage one cached from
the HDF5 recorded at the same simulator state."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cache_schemas import open_cache
from cli import app
from model.io import load_policy
from pipeline.encoders import load_image_encoder
from pipeline.sources.libero_hdf5 import FRAMES_SUFFIX, read_frames_file
from pipeline.preprocess import preprocess_frames
from pipeline.tiny_encoders import TINY_VIT
from simulator import IMAGE_CONVENTION, LiberoEnv, frames_from_obs, state_from_obs, task_info

pytestmark = pytest.mark.sim
runner = CliRunner()
SUITE = "libero_spatial"


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, f"{args[0]}: {result.output[-3000:]}"
    return result.output


@pytest.fixture(scope="module")
def chain(tmp_path_factory, tiny_encoders):
    """make demo's chain, each stage shortened: demonstrations, expert frames and the MAE on them (as
    DEMO_CLEAN=0; the default's MAE on a raw recording is test_mae_pretrain's), cache, train, eval."""
    root = tmp_path_factory.mktemp("chain")
    invoke("demo-data", "--suite", SUITE, "--tasks", "0", "--episodes", 2, "--out", root / "raw")
    invoke("demo-frames", "--suite", SUITE, "--tasks", "0", "--episodes", 1, "--first-init", 5, "--stride", 50,
           "--out", root / "frames")
    invoke("pretrain-encoder", root / "frames", "--out", root / "mae.safetensors", "--steps", 2, "--batch-size", 4,
           "--device", "cpu")
    enc = ["--image-encoder", TINY_VIT, "--image-weights", root / "mae.safetensors", "--text-encoder",
           tiny_encoders["text"]]
    invoke("cache", root / "raw", "--suite", SUITE, "--out", root / "cache", *enc, "--device", "cpu",
           "--dtype", "float32", "--val-fraction", "0")
    invoke("train", "--cache", root / "cache", "--out", root / "run", "--preset", "tiny", "--max-steps", 4,
           "--device", "cpu")
    output = invoke("eval", root / "run" / "checkpoints" / "last", "--suite", SUITE, "--tasks", "0",
                    "--first-init", 2, "--episodes-per-task", 1, "--max-steps", 6, "--device", "cpu", "--video",
                    "--out", root / "eval")
    return root, output


def test_three_stages_run_together(chain):
    root, output = chain
    cache = open_cache(root / "cache")
    assert cache.manifest["counts"]["episodes"] == 2 and cache.manifest["counts"]["windows"] > 100
    summary = json.loads((root / "eval" / "summary.json").read_text())
    results = [json.loads(line) for line in (root / "eval" / "results.jsonl").read_text().splitlines()]
    assert len(results) == 1 and results[0]["init_index"] == 2 and results[0]["steps"] == 6
    assert results[0]["error"] is None and summary["suite"] == SUITE
    assert list((root / "eval").rglob("*.mp4"))
    # The evaluator instructs the task as its training data did (the BDDL's words, not LIBERO's task.language).
    _, meta = load_policy(root / "run" / "checkpoints" / "last", "cpu")
    task = task_info(SUITE, 0)
    assert meta["cache"]["instructions"] == {task.name: cache.instructions[0]}
    assert cache.instructions[0] != task.language
    assert "no training instruction" not in output


def test_expert_frames_pretrain_the_encoder_the_cache_records(chain):
    root, _ = chain
    (frames_file,) = (root / "frames").glob(f"*{FRAMES_SUFFIX}")
    frames, convention = read_frames_file(frames_file)
    n = len(frames["agentview_rgb"])
    assert convention == IMAGE_CONVENTION and 2 <= n <= 5  # ceil(steps / 50) of a successful run: 51..220 steps
    assert frames["eye_in_hand_rgb"].shape == (n, 128, 128, 3)
    assert len({frame.tobytes() for frame in frames["agentview_rgb"]}) == n  # the arm moved between them
    mae = json.loads((root / "mae.json").read_text())
    assert mae["frames"] == 2 * n
    image = open_cache(root / "cache").manifest["encoders"]["image"]
    assert image["source"] == "file" and image["checksum"] == load_image_encoder(
        TINY_VIT, weights=root / "mae.safetensors").identity["checksum"]


def test_live_observation_equals_what_stage_one_cached(chain):
    """Init state 0 was recorded as demo_0: the evaluator's first frame and state, encoded live, equal the
    cached frame 0 (same preprocessing module, same encoder, same state function)."""
    root, _ = chain
    cache = open_cache(root / "cache")
    encoder = load_image_encoder(TINY_VIT, weights=root / "mae.safetensors", dtype="float32")
    with LiberoEnv(SUITE, 0) as env:
        obs = env.reset(0)
    frames, state = frames_from_obs(obs), state_from_obs(obs)
    for view in ("primary", "wrist"):
        live = encoder.encode(preprocess_frames(frames[view][None], IMAGE_CONVENTION)).numpy()
        cached = cache.frames(0, f"image_tokens/{view}", 0, 1).astype(np.float32)
        np.testing.assert_allclose(cached, live, rtol=2e-3, atol=2e-3)  # float16 storage
    np.testing.assert_allclose(cache.frames(0, "state/ee", 0, 1)[0], state["ee"].astype(np.float32), atol=1e-6)
    np.testing.assert_allclose(cache.frames(0, "state/gripper", 0, 1)[0], state["gripper"].astype(np.float32),
                               atol=1e-6)
