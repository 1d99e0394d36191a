"""Stage two on tiny caches made by stage one: windows and batches, data order, loss falls, exact
resume, DDP equivalence (2 gloo processes), refusal of checkpoints and caches that do not fit. CPU only."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

import cli
from cache_schemas import CacheError, open_cache, v1
from common.errors import ConfigError
from conftest import build_train_cache
from pipeline.synthetic import make_raw_suite
from training import TrainConfig, Trainer, train
from training.checkpoint import CheckpointError, checkpoint_dirs, load_train_state
from training.data import Geometry, HostMemory, WindowBatches, WindowIndex, pooled_stats
from common.threads import ordered_map
from training.loader import EpisodeFrames, bytes_per_window, micro_batches
from training.order import DataOrder

def edited_copy(cache: Path, out: Path, edit) -> Path:
    """A cache sharing `cache`'s shards, with an edited manifest."""
    out.mkdir()
    for p in cache.iterdir():
        (out / p.name).symlink_to(p) if p.name == "shards" else (
            shutil.copytree(p, out / p.name) if p.is_dir() else shutil.copy(p, out / p.name))
    manifest = json.loads((out / "manifest.json").read_text())
    edit(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def tiny(cache: Path, out: Path, **overrides) -> TrainConfig:
    return TrainConfig.preset("tiny", caches=[cache], out=out, device="cpu", **overrides)


def weights(checkpoint: Path) -> dict[str, torch.Tensor]:
    return load_file(str(checkpoint / "model.safetensors"))


# ---- windows and batches ---------------------------------------------------------------------------------
def test_windows_agree_with_table_and_follow_c_h(cache_dir):
    cache = open_cache(cache_dir)
    index = WindowIndex([cache], Geometry())
    episodes = index.episodes["episode_index"][index.window_episode]
    table = cache.windows
    np.testing.assert_array_equal(episodes, table["episode_index"])
    np.testing.assert_array_equal(index.window_start, table["start"])
    np.testing.assert_array_equal(index.window_split, table["split"].astype(str))
    other = WindowIndex([cache], Geometry(context_steps=2, horizon=4))
    assert len(other.window_start) == sum(max(0, n - 5) for n in cache.episodes["length"])


def test_sample_follows_the_batch_contract(cache_dir):
    cache = open_cache(cache_dir)
    index = WindowIndex([cache], Geometry())
    w = 5
    ep, u = int(index.window_episode[w]), int(index.window_start[w])
    e, i = int(index.episodes["episode_index"][ep]), u + 2
    batches = WindowBatches(index)
    s = {k: v[1] for k, v in batches.fill([0, w]).items()}  # window w in slot 1 of a batch
    d = cache.token_dim
    assert s["primary_tokens"].shape == s["wrist_tokens"].shape == (3, 197, d)
    assert s["state_ee"].shape == (3, 6) and s["state_gripper"].shape == (3, 2)
    assert s["actions"].shape == (7, 7) and s["rgb_target"].shape == (128, 768)
    np.testing.assert_array_equal(s["primary_tokens"], cache.frames(e, "image_tokens/primary", u, u + 3))
    np.testing.assert_array_equal(s["actions"], cache.frames(e, "action", i, i + 7))  # raw, a_i .. a_{i+6}
    np.testing.assert_array_equal(s["rgb_target"][:64], cache.frames(e, "rgb_target/primary", i + 7, i + 8)[0])
    np.testing.assert_array_equal(s["rgb_target"][64:], cache.frames(e, "rgb_target/wrist", i + 7, i + 8)[0])
    task = cache.episodes["task_index"][cache.episodes["episode_index"] == e][0]
    np.testing.assert_array_equal(s["text_embeds"], cache.text_embeds[task])
    # an episode buffer (episode mode) gives the very same window
    buffer = EpisodeFrames(index, np.array([ep]), torch.device("cpu"))
    b = {k: v[0] for k, v in index.decode(buffer.gather([w])).items()}
    assert all(torch.equal(s[k], b[k]) for k in s)


def test_fewer_rgb_tokens_train_on_an_evenly_spaced_subgrid(cache_dir, tmp_path):
    """--rgb-patches 16 predicts 16 of the 64 cached patches per camera: rows and cols 0, 4, 9, 13 of 14."""
    target = open_cache(cache_dir).manifest["preprocessing"]["rgb_target"]
    keep = v1.target_subgrid(target, 16)
    assert [target["patch_indices"][k] for k in keep] == [r * 14 + c for r in (0, 4, 9, 13) for c in (0, 4, 9, 13)]
    assert v1.target_subgrid(target, 64) == list(range(64))
    for bad in (15, 36, 1, 100):  # not square, not on the cached grid, too few, too many
        with pytest.raises(ValueError, match="RGB"):
            v1.target_subgrid(target, bad)
    assert Trainer(tiny(cache_dir, tmp_path / "all")).rgb_keep is None
    trainer = Trainer(tiny(cache_dir, tmp_path / "sub", rgb_patches=16))
    assert trainer.policy.config.rgb_patches_per_camera == 16
    batches = micro_batches(trainer.order, 0, 0)
    batch = next(batches)
    cut = trainer._to_device(batch)["rgb_target"]  # cut, then normalized on the device
    whole = trainer.index.decode(batch)["rgb_target"]
    torch.testing.assert_close(cut, whole[:, keep + [64 + k for k in keep]], rtol=0, atol=0)
    assert torch.isfinite(trainer.train_step(batches)).all()
    checkpoint = trainer._save()
    assert Trainer(tiny(cache_dir, tmp_path / "fine", init=checkpoint)).policy.config.rgb_patches_per_camera == 16
    with pytest.raises(CheckpointError, match="16 RGB patches per camera"):
        Trainer(tiny(cache_dir, tmp_path / "other", init=checkpoint, rgb_patches=64))


def test_data_order_is_pure_disjoint_and_skips_ahead(cache_dir):
    index = WindowIndex([open_cache(cache_dir)], Geometry())
    one = DataOrder(index, "window", batch_size=2, grad_accum=2, seed=3)
    ranks = [DataOrder(index, "window", batch_size=2, grad_accum=1, seed=3, rank=r, world=2) for r in (0, 1)]
    np.testing.assert_array_equal(one.window_stream(1), one.window_stream(1))
    assert not np.array_equal(one.window_stream(0), one.window_stream(1))
    # the same global batches: rank r takes micro-batch r of each step, as accumulation step r does alone
    split = np.stack([r.window_stream(1).reshape(-1, 2) for r in ranks], 1).reshape(-1)
    np.testing.assert_array_equal(split, one.window_stream(1))
    episodic = [DataOrder(index, "episode", 2, 1, seed=3, rank=r, world=2, shuffle_episodes=2) for r in (0, 1)]
    eps = [np.concatenate([e for e, _ in o.episode_groups(0)]) for o in episodic]
    assert not set(eps[0]) & set(eps[1])  # each rank reads its own episodes
    for order in (one, episodic[0]):  # resuming at micro-batch k yields the tail of the epoch
        full = [b["actions"] for b in micro_batches(order, 0, 0)]
        tail = [b["actions"] for b in micro_batches(order, 0, 3)]
        assert len(full) == order.steps_per_epoch * order.grad_accum
        assert all(torch.equal(a, b) for a, b in zip(full[3:], tail, strict=True))
    # loader threads change nothing, in either mode
    for order in (one, episodic[0]):
        assert all(torch.equal(a[k], b[k]) for a, b in zip(micro_batches(order, 0, 0),
                                                             micro_batches(order, 0, 0, workers=2), strict=True)
                   for k in a)
    assert bytes_per_window(index, "episode") < bytes_per_window(index, "window")


def test_ordered_map_keeps_order_and_raises_at_the_failing_item():
    second_done = threading.Event()

    def square(x):
        if x == 0:  # the first item finishes last
            assert second_done.wait(timeout=10)
        if x == 1:
            second_done.set()
        if x == 5:
            raise KeyError("item 5")
        return x * x

    assert list(ordered_map(square, range(5), threads=2, ahead=4)) == [0, 1, 4, 9, 16]
    results = ordered_map(square, range(8), threads=2, ahead=3)
    assert [next(results) for _ in range(5)] == [0, 1, 4, 9, 16]
    with pytest.raises(KeyError, match="item 5"):
        next(results)
    assert list(ordered_map(square, [3, 2], threads=0, ahead=0)) == [9, 4]


def test_host_memory_is_recycled_only_once_nothing_views_it():
    memory = HostMemory()
    batch = memory.empty((4, 5), torch.float32)
    batch.fill_(1.0)
    view, address = batch[1], batch.data_ptr()
    del batch
    other = memory.empty((4, 5), torch.float32)  # the view still holds the first buffer
    assert other.data_ptr() != address and float(view.sum()) == 5.0
    del view
    assert memory.empty((4, 5), torch.float32).data_ptr() == address
    # a slightly smaller request (an episode a few frames shorter) takes the same buffer: sizes are classes
    assert memory.empty((19,), torch.float32).data_ptr() == address
    assert memory.empty((2, 5), torch.float16).shape == (2, 5)  # another size: fresh memory


def test_pooled_stats_are_count_weighted():
    x = np.random.default_rng(0).standard_normal((30, 7)) * 3 + 1
    def stats(a):
        return {k: {"mean": a.mean(0).tolist(), "std": a.std(0).tolist(), "min": a.min(0).tolist(),
                    "max": a.max(0).tolist(), "count": len(a)} for k in ("action", "state_ee", "state_gripper",
                                                                          "state_joint")}
    pooled = pooled_stats([SimpleNamespace(stats=stats(x[:8])), SimpleNamespace(stats=stats(x[8:]))])["action"]
    ref = stats(x)["action"]
    for k in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(pooled[k], ref[k], rtol=1e-12, atol=1e-12)
    assert pooled["count"] == 30


# ---- the loop -------------------------------------------------------------------------------------------
def test_loss_falls_and_the_run_is_written(cache_dir, tmp_path):
    from training import Trainer

    run = tmp_path / "run"
    trainer = Trainer(tiny(cache_dir, run, max_steps=50, batch_size=8, lr=3e-3, save_every=10, keep=2,
                           val_every=25, val_batches=None))
    before = trainer.validate()["val_loss"]  # fixed batches and noise: comparable across steps
    trainer.run()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 51))
    assert {"step", "loss", "loss_action", "loss_rgb", "lr", "samples_per_s"} <= set(rows[0])
    assert rows[-1]["val_loss"] < 0.85 * before, (before, rows[-1]["val_loss"])
    assert np.mean([r["loss"] for r in rows[-10:]]) < np.mean([r["loss"] for r in rows[:10]])
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    # checkpoints: last K kept, `last` points at the newest, loadable without unpickling
    assert [p.name for p in checkpoint_dirs(run)] == ["step_00000040", "step_00000050"]
    ckpt = run / "checkpoints" / "last"
    assert ckpt.resolve().name == "step_00000050"
    meta = json.loads((ckpt / "config.json").read_text())
    manifest = json.loads((cache_dir / "manifest.json").read_text())
    assert meta["encoders"] == manifest["encoders"] and meta["cache"]["schema_version"] == 2
    assert meta["stats"]["action"]["mean"] == manifest["stats"]["action"]["mean"]
    state = load_train_state(ckpt)
    assert state["step"] == 50 and state["optimizer"]["state"]
    # the input probe runs on the checkpoint and its cache: swapping every input moves the actions
    out = CliRunner().invoke(cli.app, ["probe-inputs", str(ckpt), "--cache", str(cache_dir), "--windows", "16"])
    assert out.exit_code == 0, out.output
    rows = dict(line.rsplit(None, 1) for line in out.output.strip().splitlines())
    assert set(rows) == {"primary camera", "wrist camera", "state", "all inputs"} and float(rows["all inputs"]) > 0


class ActsOn:
    """A stand-in policy whose action positions are a function of one input only."""

    def __init__(self, key: str):
        self.key = key

    def predict_action_chunk(self, obs, generator=None):
        x = obs[self.key].flatten(1).float()[:, :3]
        return torch.cat([x, torch.zeros(len(x), 4)], 1)[:, None].repeat(1, 7, 1)


@pytest.mark.parametrize("key,group", [("state_ee", "state"), ("wrist_tokens", "wrist camera"),
                                       ("primary_tokens", "primary camera")])
def test_input_probe_finds_the_input_a_policy_acts_on(cache_dir, key, group):
    from training.probe import input_sensitivity

    index = WindowIndex([open_cache(cache_dir)], Geometry())
    s = input_sensitivity(ActsOn(key), WindowBatches(index), list(range(12)), batch_size=5)
    assert s[group] > 0 and s[group] == pytest.approx(s["all inputs"])
    assert all(v == 0 for g, v in s.items() if g not in (group, "all inputs")), s


def test_only_trainable_modules_are_built(cache_dir, tmp_path):
    from training import Trainer

    trainer = Trainer(tiny(cache_dir, tmp_path / "run"))
    params = list(trainer.policy.parameters())
    assert all(p.requires_grad for p in params)
    in_optimizer = {id(p) for g in trainer.optimizer.param_groups for p in g["params"]}
    assert in_optimizer == {id(p) for p in params}
    names = {type(m).__name__ for m in trainer.policy.modules()}
    assert not {n for n in names if "VisionTransformer" in n or "CLIP" in n}, names  # no frozen encoder


@pytest.mark.parametrize("shuffle", ["window", "episode"])
def test_resume_is_exact(cache_dir, tmp_path, shuffle):
    """Stopped at step 7 (mid epoch 0, 11 or 10 steps per epoch) and resumed, a run reaches the same step-14
    state as without the stop."""
    cfg = dict(max_steps=14, batch_size=2, grad_accum=2, save_every=7, keep=5, ema_decay=0.9, log_every=7,
               val_every=100, shuffle=shuffle, shuffle_episodes=2)
    whole = train(tiny(cache_dir, tmp_path / "whole", **cfg))
    part = tmp_path / "part"
    (part / "checkpoints").mkdir(parents=True)
    shutil.copytree(tmp_path / "whole" / "checkpoints" / "step_00000007", part / "checkpoints" / "step_00000007")
    resumed = train(tiny(cache_dir, part, resume=True, **cfg))
    a, b = weights(whole), weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert all(torch.equal(x, y) for x, y in zip(weights(whole / "ema").values(), weights(resumed / "ema").values()))
    sa, sb = load_train_state(whole), load_train_state(resumed)
    assert sa["scheduler"] == sb["scheduler"]
    assert all(torch.equal(sa["optimizer"]["state"][i]["exp_avg_sq"], sb["optimizer"]["state"][i]["exp_avg_sq"])
               for i in sa["optimizer"]["state"])
    with pytest.raises(CheckpointError, match=r"other settings \(lr: recorded 0.001, now 0.01\)"):
        train(tiny(cache_dir, part, resume=True, **{**cfg, "lr": 1e-2}))
    with pytest.raises(CheckpointError, match="--resume"):
        train(tiny(cache_dir, part, **cfg))


def test_config_nests_the_network_and_reads_runs_recorded_flat():
    cfg = TrainConfig.preset("demo", context_steps=2, loss_reduction="sum", rgb_patches=16)
    assert (cfg.network.preset, cfg.network.state_noise, cfg.network.context_steps) == ("demo", 0.5, 2)
    assert cfg.network.overrides()["rgb_patches_per_camera"] == 16
    assert TrainConfig.preset("demo").network.context_steps == 3  # the preset itself is untouched
    recorded = json.loads(json.dumps(cfg.to_dict()))
    assert recorded["network"]["loss_reduction"] == "sum" and "loss_reduction" not in recorded
    assert TrainConfig.from_dict(recorded) == cfg
    flat = {k: v for k, v in recorded.items() if k != "network"}
    flat |= {"model": "demo", "context_steps": 2, "horizon": 7, "w_action": 0.1, "w_rgb": 0.001,
             "loss_reduction": "sum", "state_noise": 0.5, "rgb_patches": 16}
    assert TrainConfig.from_dict(flat) == cfg
    with pytest.raises(ConfigError, match=r"network\.bogus"):
        TrainConfig.from_dict({**recorded, "network": {**recorded["network"], "bogus": 1}})
    with pytest.raises(ConfigError, match="both"):
        TrainConfig.from_dict({**recorded, "state_noise": 0.5})


def test_a_run_recorded_flat_resumes_and_names_network_differences(cache_dir, tmp_path):
    cfg = dict(max_steps=2, batch_size=2, val_every=100, save_every=100, state_noise=0.25)
    checkpoint = train(tiny(cache_dir, tmp_path / "run", **cfg))
    state = load_train_state(checkpoint)
    network = state["config"].pop("network")
    state["config"] |= {"model" if k == "preset" else k: v for k, v in network.items()}  # the older flat form
    torch.save(state, checkpoint / "train_state.pt")
    assert Trainer(tiny(cache_dir, tmp_path / "run", resume=True, **cfg)).step == 2
    with pytest.raises(CheckpointError, match=r"network\.state_noise: recorded 0.25, now 0.5"):
        Trainer(tiny(cache_dir, tmp_path / "run", resume=True, **{**cfg, "state_noise": 0.5}))


def test_ddp_two_processes_match_one(cache_dir, tmp_path):
    """Global batch 4 either way: 1 process x 2 accumulated micro-batches, or 2 gloo processes x 1."""
    common = ["--cache", str(cache_dir), "--preset", "tiny", "--max-steps", "3", "--batch-size", "2",
              "--device", "cpu", "--val-every", "100", "--workers", "0"]
    one = train(tiny(cache_dir, tmp_path / "one", max_steps=3, batch_size=2, grad_accum=2, val_every=100))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           "-m", "cli", "train", "--out", str(tmp_path / "two"), "--grad-accum", "1", *common],
                          cwd=Path(cli.__file__).parent, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    two = tmp_path / "two" / "checkpoints" / "last"
    a, b = weights(one), weights(two)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    # rank 0 alone wrote: one line per step
    assert len((tmp_path / "two" / "metrics.jsonl").read_text().splitlines()) == 3


# ---- what does not fit is refused ------------------------------------------------------------------------
def test_init_fine_tunes_and_refuses_other_encoders_or_schema(cache_dir, tmp_path):
    pretrained = train(tiny(cache_dir, tmp_path / "pre", max_steps=2, val_every=100))
    # a fine-tune cache: other episodes (other statistics), the same encoders
    other = build_train_cache(make_raw_suite(tmp_path / "raw2", [[17, 15, 21]], seed=1), tmp_path / "cache2",
                  {"image": open_cache(cache_dir).encoders["image"]["file"],
                   "text": open_cache(cache_dir).encoders["text"]["name"]})
    from training import Trainer

    tuned = Trainer(tiny(other, tmp_path / "tune", init=pretrained))
    start = weights(pretrained)
    net = {k: v for k, v in tuned.policy.state_dict().items() if k.startswith("net.")}
    assert all(torch.equal(start[k], v) for k, v in net.items())
    assert tuned.policy.stats["action"]["mean"] == open_cache(other).stats["action"]["mean"]
    assert tuned.step == 0 and not tuned.optimizer.state
    # both caches at once: windows of both, statistics pooled
    both = Trainer(TrainConfig.preset("tiny", caches=[cache_dir, other], out=tmp_path / "both", device="cpu"))
    caches = [open_cache(cache_dir), open_cache(other)]
    assert len(both.order.windows) == sum(c.manifest["counts"]["train_windows"] for c in caches)
    assert both.policy.stats["action"]["count"] == sum(c.stats["action"]["count"] for c in caches)

    bad = tmp_path / "bad"
    shutil.copytree(pretrained, bad)
    meta = json.loads((bad / "config.json").read_text())
    meta["encoders"]["image"]["checksum"] = "sha256:0000"
    (bad / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="other frozen encoders.*image.checksum"):
        Trainer(tiny(cache_dir, tmp_path / "t1", init=bad))
    meta["cache"]["schema_version"] = 0  # a cache whose inputs meant something else
    (bad / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="schema version 0"):
        Trainer(tiny(cache_dir, tmp_path / "t2", init=bad))
    v1_trained = tmp_path / "v1_trained"  # version 1 stored the same inputs: its checkpoints still fit
    shutil.copytree(pretrained, v1_trained)
    meta = json.loads((v1_trained / "config.json").read_text())
    meta["cache"]["schema_version"] = 1
    (v1_trained / "config.json").write_text(json.dumps(meta))
    Trainer(tiny(cache_dir, tmp_path / "t3", init=v1_trained))


def test_caches_of_another_schema_or_encoder_are_refused(cache_dir, tmp_path):
    old = edited_copy(cache_dir, tmp_path / "v1", lambda m: m.update(schema_version=1))
    with pytest.raises(CacheError, match="schema version 1, this code reads version 2; rebuild"):
        train(tiny(old, tmp_path / "r1"))
    def other_encoder(m):
        m["encoders"]["text"]["checksum"] = "sha256:ffff"
    other = edited_copy(cache_dir, tmp_path / "other", other_encoder)
    with pytest.raises(CacheError, match="other frozen encoders"):
        train(TrainConfig.preset("tiny", caches=[cache_dir, other], out=tmp_path / "r2", device="cpu"))


def test_each_task_keeps_one_instruction_across_caches(cache_dir, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from training.data import task_instructions

    cache = open_cache(cache_dir)
    assert task_instructions([cache]) == {f"TASK_{t}_pick_thing_{t}": f"pick up thing {t} and place it"
                                          for t in range(len(cache.instructions))}
    reworded = edited_copy(cache_dir, tmp_path / "reworded", lambda m: None)
    tasks = pq.read_table(reworded / "tasks.parquet")
    words = ["pick thing 0 up"] + tasks.column("instruction").to_pylist()[1:]
    pq.write_table(tasks.set_column(1, "instruction", pa.array(words)), reworded / "tasks.parquet")
    with pytest.raises(CacheError, match="TASK_0_pick_thing_0 is instructed"):
        Trainer(TrainConfig.preset("tiny", caches=[cache_dir, reworded], out=tmp_path / "r", device="cpu"))


def test_action_only_objective_trains_actions_and_leaves_the_rgb_path_untrained(cache_dir, tmp_path):
    """--objective action-only: the RGB tokens and head are built, yet no gradient reaches them; the action loss
    still falls; the choice is recorded in train_config.json."""
    def gradients(objective: str) -> dict[str, torch.Tensor]:
        trainer = Trainer(tiny(cache_dir, tmp_path / objective, objective=objective))
        batch = WindowBatches(trainer.index).fill(list(range(4)))
        trainer.policy.compute_loss(batch, torch.Generator().manual_seed(0))["loss"].backward()
        return {name: p.grad for name, p in trainer.policy.named_parameters()}

    world, action_only = gradients("world"), gradients("action-only")
    assert world.keys() == action_only.keys()  # the same network
    rgb = [n for n in world if ".rgb_" in n or n.startswith("rgb_")]
    assert rgb and any(world[n].abs().sum() > 0 for n in rgb)  # (zero-initialized heads get none at first)
    assert all(action_only[n] is None or not action_only[n].any() for n in rgb)
    assert action_only["net.action_head.linear.weight"].abs().sum() > 0

    trainer = Trainer(tiny(cache_dir, tmp_path / "run", objective="action-only", max_steps=50, batch_size=8,
                           lr=3e-3, val_every=25, val_batches=None))
    before = trainer.validate()["val_loss_action"]  # fixed batches and noise: comparable across steps
    trainer.run()
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["val_loss_action"] < 0.85 * before, (before, rows[-1]["val_loss_action"])
    assert all(r["loss"] == pytest.approx(0.1 * r["loss_action"]) for r in rows)  # w_action x L_action alone

    cli_run = tmp_path / "cli_run"
    result = CliRunner().invoke(cli.app, ["train", "--cache", str(cache_dir), "--out", str(cli_run), "--preset",
                                          "tiny", "--objective", "action-only", "--max-steps", "1", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    assert json.loads((cli_run / "train_config.json").read_text())["network"]["objective"] == "action-only"
    with pytest.raises(ConfigError, match="objective"):
        tiny(cache_dir, cli_run, objective="rgb-only")
