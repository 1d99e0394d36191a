"""Stage three in the real LIBERO simulator (CPU, EGL via Mesa): a tiny random checkpoint runs short episodes
through `worlddit eval`, writing every output; then the resume path and the crash path."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from cli import app  # noqa: E402
from common.errors import ConfigError  # noqa: E402
from evaluation.runner import EvalConfig, evaluate  # noqa: E402
from evaluation.workers import SimulatorEnv  # noqa: E402

pytestmark = pytest.mark.sim
SUITE, MAX_STEPS = "libero_spatial", 6


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from model.config import WorldDiTConfig
    from model.io import save_policy
    from model.policy import WorldDiTPolicy
    from pipeline.encoders import load_image_encoder, load_text_encoder
    from pipeline.tiny_encoders import TINY_VIT, save_tiny_encoders

    root = tmp_path_factory.mktemp("tiny")
    files = save_tiny_encoders(root / "encoders")
    image, text = load_image_encoder(TINY_VIT, weights=files["image"]), load_text_encoder(str(files["text"]))
    identity = {"image": image.identity, "text": text.identity, "compute_dtype": "float32"}

    def stats(dim, std):
        return {"mean": [0.0] * dim, "std": [std] * dim, "min": [-1.0] * dim, "max": [1.0] * dim}

    torch.manual_seed(0)
    config = WorldDiTConfig.tiny(token_dim=image.token_dim, text_dim=text.dim)
    policy = WorldDiTPolicy(config, {"action": stats(7, 0.3), "state_ee": stats(6, 1.0),
                                     "state_gripper": stats(2, 0.04)})
    save_policy(policy, root / "ckpt", extra={"encoders": identity})
    return root / "ckpt"


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def first_run(checkpoint, tmp_path_factory):
    """`worlddit eval` of one short episode (task 0, init state 0) with every output on."""
    out = tmp_path_factory.mktemp("eval") / "run"
    result = CliRunner().invoke(app, ["eval", str(checkpoint), "--suite", SUITE, "--out", str(out), "--tasks", "0",
                                      "--episodes-per-task", "1", "--max-steps", str(MAX_STEPS), "--device", "cpu",
                                      "--video", "--mcap"])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_one_episode_end_to_end_writes_every_output(first_run):
    from mcap.reader import make_reader

    out, output = first_run
    [line] = _lines(out / "results.jsonl")
    assert line["suite"] == SUITE and line["task"] == 0 and line["init_index"] == 0 and line["error"] is None
    assert line["task_name"].startswith("pick_up_the_black_bowl") and line["seconds"] > 0
    assert line["steps"] == MAX_STEPS and line["success"] is False  # a random policy does not solve it
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["mean_success_rate"] == 0.0 and summary["tasks"][0]["episodes"] == 1
    assert "mean success" in output
    assert line["torch_threads"] == torch.get_num_threads()

    stem = f"{SUITE}_task00_init00"
    video = _video_frames(out / "videos" / f"{stem}.mp4")
    assert video.shape[1:] == (256, 512, 3) and len(video) > MAX_STEPS  # both cameras, 2x; outcome held

    with open(out / "mcap" / f"{stem}.mcap", "rb") as f:
        reader = make_reader(f)
        schemas = {c.topic: reader.get_summary().schemas[c.schema_id].name
                   for c in reader.get_summary().channels.values()}
        messages = {}
        for _, channel, message in reader.iter_messages():
            messages.setdefault(channel.topic, []).append(json.loads(message.data))
    assert schemas["/camera/primary"] == schemas["/camera/wrist"] == "foxglove.CompressedImage"
    counts = {topic: len(m) for topic, m in messages.items()}
    assert counts == {"/camera/primary": MAX_STEPS + 1, "/camera/wrist": MAX_STEPS + 1, "/state": MAX_STEPS + 1,
                      "/action": MAX_STEPS, "/predicted_chunk": 2, "/outcome": 1}  # chunks at steps 0 and 3
    import base64

    import cv2

    jpeg = np.frombuffer(base64.b64decode(messages["/camera/wrist"][0]["data"]), np.uint8)
    assert cv2.imdecode(jpeg, cv2.IMREAD_COLOR).shape == (128, 128, 3)
    assert np.array(messages["/predicted_chunk"][1]["actions"]).shape == (7, 7)
    assert all(abs(m["action"][6]) == 1.0 for m in messages["/action"])  # gripper binarized
    assert messages["/outcome"] == [{"step": MAX_STEPS, "outcome": "failure"}]
    assert not list(out.rglob("*.partial.*"))


def _video_frames(path) -> np.ndarray:
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader])


def _config(checkpoint, out, max_steps=MAX_STEPS, **kw):
    return EvalConfig(checkpoint=checkpoint, suite=SUITE, out=out, tasks=[0], max_steps=max_steps, device="cpu", **kw)


def test_resume_skips_finished_episodes(first_run, checkpoint, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(first_run[0], out)
    first = (out / "results.jsonl").read_text()
    with pytest.raises(ConfigError, match="--resume"):
        evaluate(_config(checkpoint, out, episodes_per_task=1))
    with pytest.raises(ValueError, match="max_steps"):
        evaluate(_config(checkpoint, out, max_steps=MAX_STEPS + 1, episodes_per_task=1, resume=True))
    summary = evaluate(_config(checkpoint, out, episodes_per_task=2, resume=True))
    assert (out / "results.jsonl").read_text().startswith(first)  # the finished episode was not rerun
    assert [line["init_index"] for line in _lines(out / "results.jsonl")] == [0, 1]
    assert summary["complete"] and summary["episodes"] == 2


class FaultyEnv(SimulatorEnv):
    """The real environment, with faults: init state 0's worker process dies mid-episode (as a segfault in the
    simulator would), init state 1's simulation diverges (huge joint velocities)."""

    def reset(self, init_index):
        self._init_index, self._steps = init_index, 0
        return super().reset(init_index)

    def step(self, action):
        self._steps += 1
        if self._init_index == 0 and self._steps == 3:
            os._exit(1)
        if self._init_index == 1 and self._steps == 2:
            self._env.raw.sim.data.qvel[:] = 1e12
        return super().step(action)


def test_faults_mark_their_episode_and_the_run_goes_on(checkpoint, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working directory
    out = tmp_path / "run"
    summary = evaluate(_config(checkpoint, out, episodes_per_task=2), env_factory=FaultyEnv)
    crashed, diverged = _lines(out / "results.jsonl")
    assert crashed["init_index"] == 0 and crashed["success"] is False and crashed["steps"] == 2
    assert "worker process died (exit code 1)" in crashed["error"]
    # the replacement worker ran the next episode, up to its own fault
    assert diverged["init_index"] == 1 and diverged["steps"] == 1 and "SimulationUnstable" in diverged["error"]
    assert summary["errors"] == 2 and summary["episodes"] == 2 and summary["mean_success_rate"] == 0.0
    # an error says nothing of the policy: a resumed run (without the faults) plays both episodes again
    summary = evaluate(_config(checkpoint, out, episodes_per_task=2, resume=True))
    rerun = sorted((line["init_index"], line["error"]) for line in _lines(out / "results.jsonl")[2:])
    assert rerun == [(0, None), (1, None)]
    assert summary["errors"] == 0 and summary["episodes"] == 2


def test_a_checkpoint_whose_encoders_differ_is_refused(checkpoint, tmp_path):
    from pipeline.encoders import EncoderMismatchError

    altered = tmp_path / "ckpt"
    shutil.copytree(checkpoint, altered)
    meta = json.loads((altered / "config.json").read_text())
    meta["encoders"]["image"]["checksum"] = "sha256:" + "0" * 64
    (altered / "config.json").write_text(json.dumps(meta))
    with pytest.raises(EncoderMismatchError, match="image encoder"):
        evaluate(_config(altered, tmp_path / "run"))
    del meta["encoders"]
    (altered / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="names no frozen encoders"):
        evaluate(_config(altered, tmp_path / "run2"))


def test_encoders_moved_since_training_are_given_to_eval_and_checked(checkpoint, tmp_path):
    from pipeline.encoders import EncoderMismatchError, EncoderWeightsNotFound

    meta = json.loads((checkpoint / "config.json").read_text())
    image_file, text_dir = meta["encoders"]["image"]["file"], meta["encoders"]["text"]["name"]
    moved = tmp_path / "ckpt"
    shutil.copytree(checkpoint, moved)
    meta["encoders"]["image"]["file"] = str(tmp_path / "gone" / "vit.safetensors")
    meta["encoders"]["text"]["name"] = str(tmp_path / "gone" / "text")
    (moved / "config.json").write_text(json.dumps(meta))
    with pytest.raises(EncoderWeightsNotFound, match=f"recorded at {tmp_path / 'gone'}.*--image-weights"):
        evaluate(_config(moved, tmp_path / "run"))
    with pytest.raises(EncoderWeightsNotFound, match="--text-encoder DIR"):
        evaluate(_config(moved, tmp_path / "run", image_weights=Path(image_file)))
    weights = shutil.copy(image_file, tmp_path / "vit.safetensors")
    text_dir = shutil.copytree(text_dir, tmp_path / "text")
    summary = evaluate(_config(moved, tmp_path / "run2", max_steps=1, episodes_per_task=1,
                               image_weights=weights, text_encoder=str(text_dir)))
    assert summary["episodes"] == 1 and summary["errors"] == 0
    other = tmp_path / "other.safetensors"  # the same model with other weights: refused by checksum
    from safetensors.torch import load_file, save_file
    save_file({k: v + 1 for k, v in load_file(weights).items()}, str(other))
    with pytest.raises(EncoderMismatchError, match="image encoder"):
        evaluate(_config(moved, tmp_path / "run3", image_weights=other, text_encoder=str(text_dir)))


class InstantEnv:
    """No simulator: init state i succeeds after 1 + i steps (for the torchrun split, where only logic counts)."""

    def __init__(self, suite, task):
        pass

    def reset(self, init_index):
        self._left = 1 + init_index
        frame = np.zeros((128, 128, 3), np.uint8)
        self._obs = {"primary": frame, "wrist": frame, "ee": np.zeros(6), "gripper": np.zeros(2)}
        return self._obs

    def step(self, action):
        self._left -= 1
        return self._obs, self._left == 0

    def close(self):
        pass


def _rank(rank, port, checkpoint, out):
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    evaluate(_config(checkpoint, out, episodes_per_task=5), env_factory=InstantEnv)


def test_torchrun_ranks_split_the_episodes_and_rank_0_summarizes(checkpoint, tmp_path):
    import multiprocessing as mp
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    ranks = [ctx.Process(target=_rank, args=(r, port, checkpoint, tmp_path / "run")) for r in range(2)]
    for p in ranks:
        p.start()
    for p in ranks:
        p.join(timeout=300)
    assert [p.exitcode for p in ranks] == [0, 0]
    lines = _lines(tmp_path / "run" / "results.jsonl")
    assert sorted(line["init_index"] for line in lines) == [0, 1, 2, 3, 4]  # each pair once, by one rank
    assert {line["init_index"]: line["steps"] for line in lines} == {i: 1 + i for i in range(5)}
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["complete"] and summary["mean_success_rate"] == 1.0


# ---- the simulator check before the first episode -------------------------------------------------------
def test_the_simulator_is_checked_once_before_any_episode_and_recorded(checkpoint, tmp_path, monkeypatch):
    from common.errors import UserError
    from simulator import fingerprint

    calls = []

    def precheck(suite, tasks, allow_drift, workers=1):
        calls.append((suite, tasks, allow_drift))
        return {"versions": {"mujoco": "test"}, "allowed_drift": allow_drift}

    monkeypatch.setattr(fingerprint, "precheck", precheck)
    summary = evaluate(_config(checkpoint, tmp_path / "run", episodes_per_task=2, allow_sim_drift=True),
                       env_factory=InstantEnv)
    assert calls == [(SUITE, [0], True)]
    assert summary["simulator"] == {"versions": {"mujoco": "test"}, "allowed_drift": True}
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["simulator"] == summary["simulator"]

    class Drift(UserError):
        pass

    def refuse(suite, tasks, allow_drift, workers=1):
        raise Drift(f"{suite} task {tasks[0]}: the bowl settles 6.2 cm from where LIBERO's init state holds it")

    monkeypatch.setattr(fingerprint, "precheck", refuse)
    with pytest.raises(Drift, match="task 0: the bowl"):
        evaluate(_config(checkpoint, tmp_path / "refused", episodes_per_task=2), env_factory=InstantEnv)
    assert not (tmp_path / "refused" / "results.jsonl").exists()  # refused before the first episode


# ---- same inputs, same outcomes; shards merged = one run -------------------------------------------------
REPRO_STEPS, REPRO_INITS = 4, 3  # two chunks per episode: the second depends on the simulated observations
CHECKED = {"versions": {"mujoco": "as installed"}, "drift": []}


def _unchecked(patch) -> None:
    """The simulator check replaced by a fixed record: these tests are about the episodes (the check has its own
    tests), and the shards' records must then agree with the unsharded run's to the letter."""
    from simulator import fingerprint

    patch.setattr(fingerprint, "precheck", lambda suite, tasks, allow_drift, workers=1: CHECKED)


def _outcomes(out):
    return [(r["task"], r["init_index"], r["success"], r["steps"], r["error"], r["actions"])
            for r in _lines(out / "results.jsonl")]


def test_same_inputs_same_episodes_on_one_or_two_environments_and_shards_merged_as_one_run(checkpoint, tmp_path,
                                                                                             monkeypatch):
    """One run on one environment; the same split in two shards, the first on two environments (batched and
    interleaved otherwise), merged: every episode the same, success, steps and the hash of its actions."""
    _unchecked(monkeypatch)
    evaluate(_config(checkpoint, tmp_path / "one_run", max_steps=REPRO_STEPS, episodes_per_task=REPRO_INITS, seed=3))
    reference = _outcomes(tmp_path / "one_run")
    assert [o[1] for o in reference] == list(range(REPRO_INITS)) and all(o[4] is None for o in reference)
    assert len({o[5] for o in reference}) == REPRO_INITS  # each episode its own noise, so its own actions

    runner = CliRunner()
    args = ["--suite", SUITE, "--tasks", "0", "--episodes-per-task", str(REPRO_INITS), "--max-steps",
            str(REPRO_STEPS), "--device", "cpu", "--seed", "3"]
    first = runner.invoke(app, ["eval", str(checkpoint), "--out", str(tmp_path / "s0"), "--shard", "0/2",
                                "--num-envs", "2", *args])
    assert first.exit_code == 0, first.output
    assert [line["init_index"] for line in _lines(tmp_path / "s0" / "results.jsonl")] in ([0, 2], [2, 0])
    assert json.loads((tmp_path / "s0" / "summary.json").read_text())["shard"] == "0/2"
    evaluate(replace(_config(checkpoint, tmp_path / "s1", max_steps=REPRO_STEPS, episodes_per_task=REPRO_INITS,
                             seed=3), shard_index=1, shard_count=2))
    merged = runner.invoke(app, ["eval-merge", str(tmp_path / "s1"), str(tmp_path / "s0"), "--out",
                                 str(tmp_path / "merged")])
    assert merged.exit_code == 0, merged.output
    assert _outcomes(tmp_path / "merged") == reference  # episode for episode, in plan order
    assert (json.loads((tmp_path / "merged" / "summary.json").read_text())
            == json.loads((tmp_path / "one_run" / "summary.json").read_text()))
