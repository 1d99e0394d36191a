"""Where a reproduction of the paper on other hardware would silently differ from it: the global batch on any
process count, the dry-run plan, the fine-tuning statistics, the loss's reduction, the evaluator's first contexts
in training, the parameter accounting, the paper's staged checkpoint selection (in the simulator). CPU only,
tiny caches and checkpoints."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

import cli
from cache_schemas import open_cache
from common.errors import ConfigError
from evaluation.agent import Agent
from evaluation.selection import stage_blocks, survivors
from model import WorldDiTConfig, WorldDiTPolicy
from model.io import load_policy
from model.params import accounting
from pipeline.encoders import load_encoders
from pipeline.sources.libero_hdf5 import LiberoFile
from test_model import CFG, make_batch, make_stats, randomized
from test_train import edited_copy, tiny
from training import TrainConfig, Trainer, train
from training.checkpoint import CheckpointError
from training.data import Geometry, WindowBatches, WindowIndex
from training.loader import EpisodeFrames, micro_batches


# ---- the global batch ------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset, micro, global_batch", [("paper", 40, 640), ("paper-finetune", 32, 512)])
def test_paper_presets_train_with_the_papers_global_batch_on_any_world(preset, micro, global_batch):
    cfg = TrainConfig.preset(preset)
    assert (cfg.batch_size, cfg.global_batch, cfg.lr) == (micro, global_batch, 1e-4)
    for world, accum in ((1, global_batch // micro), (8, 2), (2, global_batch // micro // 2)):
        resolved = cfg.for_world(world)
        assert resolved.grad_accum == accum and resolved.batch_size * accum * world == global_batch
        assert resolved.lr == cfg.lr  # the paper's lr, whatever the accumulation
    assert TrainConfig.preset(preset, global_batch=micro * 3).for_world(1).grad_accum == 3


def test_a_global_batch_that_does_not_divide_is_refused():
    with pytest.raises(ConfigError, match="not a multiple of micro-batch 40 x 3 ranks"):
        TrainConfig.preset("paper").for_world(3)
    with pytest.raises(ConfigError, match="--grad-accum 4"):
        TrainConfig.preset("paper", grad_accum=4).for_world(1)
    assert TrainConfig.preset("paper", grad_accum=16).for_world(1).grad_accum == 16  # agrees: accepted
    assert TrainConfig.preset("tiny", grad_accum=3).for_world(2).grad_accum == 3     # no global batch: free


def test_the_trainer_steps_with_the_global_batch(cache_dir, tmp_path):
    trainer = Trainer(tiny(cache_dir, tmp_path / "run", batch_size=2, global_batch=6))
    assert trainer.cfg.grad_accum == trainer.order.grad_accum == 3
    assert trainer.order.steps_per_epoch == len(trainer.order.windows) // 6
    # a run made with an explicit accumulation resumes under the global batch that means the same
    train(tiny(cache_dir, tmp_path / "old", batch_size=2, grad_accum=3, max_steps=2, val_every=100))
    resumed = Trainer(tiny(cache_dir, tmp_path / "old", batch_size=2, global_batch=6, max_steps=2, resume=True))
    assert resumed.step == 2
    with pytest.raises(CheckpointError, match="grad_accum: recorded 3, now 2"):
        Trainer(tiny(cache_dir, tmp_path / "old", batch_size=2, global_batch=4, max_steps=2, resume=True))


# ---- the dry run -----------------------------------------------------------------------------------------
def tree(*roots: Path) -> dict:
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for r in roots for p in sorted(r.rglob("*"))}


def test_dry_run_prints_the_plan_and_writes_nothing(cache_dir, tmp_path):
    out = tmp_path / "run"
    before = tree(tmp_path, cache_dir)
    args = ["train", "--cache", str(cache_dir), "--out", str(out), "--preset", "tiny", "--device", "cpu",
            "--batch-size", "2", "--global-batch", "4", "--dry-run"]
    result = CliRunner().invoke(cli.app, args)
    assert result.exit_code == 0, result.output
    assert tree(tmp_path, cache_dir) == before and not out.exists()
    trainer = Trainer(tiny(cache_dir, out, batch_size=2, global_batch=4))
    assert result.output.strip() == trainer.plan()
    windows = len(trainer.order.windows)
    assert f"{windows} train windows" in result.output
    assert "global batch 4 = 2 micro x 2 accumulation x 1 world" in result.output
    assert f"{windows // 4} steps/epoch" in result.output
    result = CliRunner().invoke(cli.app, [*args, "--preload", "host"])  # the plan names it; nothing is read
    assert result.exit_code == 0 and "preload host" in result.output and "read into" not in result.output


# ---- normalization statistics when fine-tuning --------------------------------------------------------------
def shifted_stats(manifest: dict) -> None:
    """Another suite's statistics: every action and state mean moved, every std doubled."""
    for key in ("action", "state_ee", "state_gripper"):
        s = manifest["stats"][key]
        s["mean"] = [m + 0.5 for m in s["mean"]]
        s["std"] = [2 * v for v in s["std"]]


@pytest.mark.parametrize("stats", ["caches", "init"])
def test_the_fine_tuned_checkpoint_holds_the_chosen_statistics(cache_dir, tmp_path, stats):
    pretrained = train(tiny(cache_dir, tmp_path / "pre", max_steps=1, val_every=100))
    suite = edited_copy(cache_dir, tmp_path / "suite", shifted_stats)
    tuned = train(tiny(suite, tmp_path / "tune", init=pretrained, stats=stats, max_steps=1, val_every=100))
    expected = (open_cache(suite) if stats == "caches" else open_cache(cache_dir)).stats
    policy, _ = load_policy(tuned)
    for key in ("action", "state_ee", "state_gripper"):
        assert policy.stats[key]["mean"] == expected[key]["mean"]
        torch.testing.assert_close(policy.normalizers[key].mean, torch.tensor(expected[key]["mean"]))
    assert open_cache(suite).stats["action"]["mean"] != open_cache(cache_dir).stats["action"]["mean"]
    # a resumed fine-tune keeps them
    resumed = Trainer(tiny(suite, tmp_path / "tune", init=pretrained, stats=stats, max_steps=1, val_every=100,
                           resume=True))
    assert resumed.step == 1 and resumed.policy.stats["action"]["mean"] == expected["action"]["mean"]


def test_init_statistics_need_an_init_checkpoint(cache_dir, tmp_path):
    with pytest.raises(ConfigError, match="--stats init .* pass --init"):
        tiny(cache_dir, tmp_path, stats="init")
    with pytest.raises(ConfigError, match="choose from"):
        tiny(cache_dir, tmp_path, stats="suite")


# ---- the loss's reduction and each term's share of the gradient --------------------------------------------
def test_the_sum_reduction_scales_each_term_by_its_elements_per_sample():
    policies = {}
    for reduction in ("mean", "sum"):
        policies[reduction] = WorldDiTPolicy(replace(CFG, loss_reduction=reduction), make_stats())
        randomized(policies[reduction].net)
        policies[reduction].net.load_state_dict(policies["mean"].net.state_dict())
    losses = {r: p.compute_loss(make_batch(), torch.Generator().manual_seed(5)) for r, p in policies.items()}
    action, rgb = CFG.horizon * CFG.action_dim, CFG.rgb_tokens * CFG.rgb_patch_dim  # the paper's: 49 and 98304
    assert (action, rgb) == (49, 98304)
    torch.testing.assert_close(losses["sum"]["loss_action"], action * losses["mean"]["loss_action"])
    torch.testing.assert_close(losses["sum"]["loss_rgb"], rgb * losses["mean"]["loss_rgb"])
    expected = CFG.w_action * action * losses["mean"]["loss_action"] + CFG.w_rgb * rgb * losses["mean"]["loss_rgb"]
    torch.testing.assert_close(losses["sum"]["loss"], expected)
    with pytest.raises(ValueError, match="loss_reduction"):
        replace(CFG, loss_reduction="norm")


def manual_shares(trainer: Trainer, batch: dict, seed: int) -> dict[str, float]:
    """The shares from two separate backward passes into .grad: of the gradient, and of AdamW's scaled
    gradient on the weights both terms reach (a weight a term does not reach keeps .grad None)."""
    grads, reached, net = {}, {}, trainer.policy.config
    params = list(trainer.policy.parameters())
    for name, w in (("action", net.w_action), ("rgb", net.w_rgb)):
        trainer.policy.zero_grad()
        (w * trainer.policy.compute_loss(batch, torch.Generator().manual_seed(seed))[f"loss_{name}"]).backward()
        grads[name] = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten() for p in params])
        reached[name] = [p.grad is not None for p in params]
    shares = {}
    for prefix, scale, keep in (("grad_share_", 1.0, torch.ones_like(grads["action"], dtype=torch.bool)),
                                ("step_share_", *adamw_scale_and_both(trainer, params, reached))):
        scaled = {k: (g * scale)[keep] for k, g in grads.items()}
        total = scaled["action"] + scaled["rgb"]
        shares |= {f"{prefix}{k}": (g @ total / total.square().sum()).item() for k, g in scaled.items()}
    return shares


def adamw_scale_and_both(trainer: Trainer, params: list, reached: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """AdamW's 1 / (sqrt(v / (1 - beta2^t)) + eps) per weight, and the mask of weights both terms reach."""
    (beta2, eps), scales, both = (trainer.cfg.betas[1], 1e-8), [], []
    for i, p in enumerate(params):
        state = trainer.optimizer.state[p]
        scales.append((1 / ((state["exp_avg_sq"] / (1 - beta2 ** state["step"].item())).sqrt() + eps)).flatten())
        both.append(torch.full((p.numel(),), reached["action"][i] and reached["rgb"][i]))
    return torch.cat(scales), torch.cat(both)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_gradient_shares_are_logged_and_leave_training_alone(cache_dir, tmp_path, reduction):
    runs = {}
    for every in (1, 100):
        out = tmp_path / f"log{every}"
        runs[every] = train(tiny(cache_dir, out, max_steps=3, log_every=every, val_every=100,
                                 loss_reduction=reduction))
    a, b = load_file(str(runs[1] / "model.safetensors")), load_file(str(runs[100] / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)  # measuring the shares changed nothing
    rows = [json.loads(line) for line in (tmp_path / "log1" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 3
    for row in rows:
        assert row["grad_share_action"] + row["grad_share_rgb"] == pytest.approx(1, abs=1e-4)
    assert "step_share_rgb" not in rows[0]  # logged before the first step: AdamW has no second moments yet
    for row in rows[1:]:
        assert row["step_share_action"] + row["step_share_rgb"] == pytest.approx(1, abs=1e-4)

    trainer = Trainer(tiny(cache_dir, tmp_path / "probe", loss_reduction=reduction))
    randomized(trainer.policy.net)  # shared weights, so the terms' gradients overlap
    trainer.train_step(micro_batches(trainer.order, 0, 0))  # AdamW now holds second moments
    batch = trainer._to_device(next(micro_batches(trainer.order, 0, 1)))
    shares = trainer.gradient_shares(batch, torch.Generator().manual_seed(3))
    expected = manual_shares(trainer, batch, 3)
    assert shares == pytest.approx(expected, rel=1e-4, abs=1e-6)
    assert 0 < shares["grad_share_rgb"] < 1 and 0 < shares["step_share_rgb"] < 1


# ---- train/eval context parity ---------------------------------------------------------------------------
class CapturingPolicy:
    """Records the observation the evaluator's agent asks a chunk for."""

    def __init__(self):
        self.config, self.calls = SimpleNamespace(context_steps=3, horizon=7, action_dim=7), []

    def predict_action_chunk(self, obs, num_steps=None, generator=None, noise=None):
        self.calls.append(obs)
        return torch.zeros(obs["state_ee"].shape[0], self.config.horizon, 7)


def test_the_evaluators_first_context_is_a_start_padded_training_window(cache_dir):
    cache = open_cache(cache_dir)
    padded, full = (WindowIndex([cache], Geometry(pad_start=pad)) for pad in (True, False))
    lengths = cache.episodes["length"]
    assert len(padded.window_start) == len(full.window_start) + 2 * len(lengths)  # C - 1 more per episode
    assert list(padded.window_start[:3]) == [-2, -1, 0] and padded.windows_per_episode[0] == lengths[0] - 7

    ep = int(np.flatnonzero(cache.episodes["split"] == "train")[0])
    demo = LiberoFile(cache_dir.parent / "raw" / cache.episodes["source_file"][ep]).load(
        cache.episodes["demo_key"][ep])
    image, text = load_encoders(cache.encoders, "cpu", cache.encoders["compute_dtype"])
    policy = CapturingPolicy()
    agent = Agent(policy, image, text, torch.device("cpu"))
    agent.start(0, cache.task_instructions[cache.episodes["task_name"][ep]])
    agent.observe({0: {"primary": demo.agentview_rgb[0], "wrist": demo.eye_in_hand_rgb[0],
                       "ee": demo.ee_states[0], "gripper": demo.gripper_states[0]}})
    agent.act([0])
    seen = policy.calls[0]

    w = int(np.flatnonzero((padded.window_episode == ep) & (padded.window_start == -2))[0])
    batches = WindowBatches(padded)
    read = batches.fill([w])
    cut = padded.decode(EpisodeFrames(padded, np.array([ep]), torch.device("cpu")).gather([w]))  # episode mode's
    for key in ("primary_tokens", "wrist_tokens", "state_ee", "state_gripper"):
        assert torch.equal(seen[key].to(read[key].dtype), read[key]), key
    # the instruction is no frame of the window (the cache embeds all of a suite's in one batch: float noise)
    torch.testing.assert_close(seen["text_embeds"], read["text_embeds"])
    assert all(torch.equal(read[k], cut[k]) for k in read)
    np.testing.assert_array_equal(read["actions"][0], demo.actions[:7])  # a_0 .. a_6, what step 0 asks for
    e = int(cache.episodes["episode_index"][ep])
    target = cache.frames(e, "rgb_target/primary", 7, 8)[0]  # still frame i + H
    np.testing.assert_array_equal(read["rgb_target"][0, :64], target)
    # the next padded window: [f0, f0, f1]
    np.testing.assert_array_equal(batches.fill([w + 1])["state_ee"][0], demo.ee_states[[0, 0, 1]])


def test_paper_presets_train_on_start_padded_windows(cache_dir, tmp_path):
    assert TrainConfig.preset("paper").pad_start and TrainConfig.preset("paper-finetune").pad_start
    plain, padded = (Trainer(tiny(cache_dir, tmp_path / str(pad), pad_start=pad)) for pad in (False, True))
    train_episodes = len(plain.order.episodes)
    assert len(padded.order.windows) == len(plain.order.windows) + 2 * train_episodes
    assert f"{len(padded.order.windows)} train windows (start-padded)" in padded.plan()
    assert torch.isfinite(padded.train_step(micro_batches(padded.order, 0, 0))).all()


# ---- the parameter count -----------------------------------------------------------------------------------
def test_the_accounting_of_the_papers_counts():
    rows = {what.strip(): (round(n / 1e4) / 100, round(paper / 1e4) / 100)
            for what, n, paper in accounting(WorldDiTConfig.paper())}
    assert list(rows.values()) == [(105.85, 135.11), (131.04, 135.11), (135.21, 135.11), (124.74, 135.11),
                                   (263.19, 263.98)]
    result = CliRunner().invoke(cli.app, ["params", "--accounting", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["accounting"][0]["ours"] == json.loads(result.output)["trainable"]


# ---- staged checkpoint selection ------------------------------------------------------------------------------
def test_halving_stages_and_survivors():
    assert stage_blocks(2, 30) == [(0, 30)]
    assert stage_blocks(8, 30) == [(0, 10), (10, 10), (20, 10)]
    assert stage_blocks(5, 30) == [(0, 10), (10, 10), (20, 10)]  # ceil(log2 5) = 3 stages
    assert stage_blocks(1, 4) == [(0, 4)]
    with pytest.raises(ConfigError, match="3 halving stages"):
        stage_blocks(8, 2)
    a, b, c, d = (Path(f"step_{i}") for i in range(4))
    assert survivors([a, b, c, d], {a: 5, b: 7, c: 5, d: 1}, 2) == [b, c]  # the tie 5-5 goes to the later c
    assert survivors([a, b], {a: 0, b: 0}, 1) == [b]


def save_checkpoints(run: Path, seeds: tuple[int, ...]) -> list[Path]:
    """Tiny random policies with the tiny encoders' identity, as a run's checkpoints/step_N."""
    from model.io import save_policy
    from pipeline.encoders import load_image_encoder, load_text_encoder
    from pipeline.tiny_encoders import TINY_VIT, save_tiny_encoders

    files = save_tiny_encoders(run / "encoders")
    image, text = load_image_encoder(TINY_VIT, weights=files["image"]), load_text_encoder(str(files["text"]))
    identity = {"image": image.identity, "text": text.identity, "compute_dtype": "float32"}
    out = []
    for step, seed in enumerate(seeds, 1):
        torch.manual_seed(seed)
        policy = WorldDiTPolicy(WorldDiTConfig.tiny(token_dim=image.token_dim, text_dim=text.dim), make_stats())
        out.append(run / "checkpoints" / f"step_{step:08d}")
        save_policy(policy, out[-1], extra={"encoders": identity})
    return out


@pytest.mark.sim
def test_selection_in_the_simulator_is_resumable_and_reports_both_rates(tmp_path):
    steps = save_checkpoints(tmp_path / "run", (0, 1))
    out = tmp_path / "select"
    args = ["select", str(tmp_path / "run"), "--suite", "libero_spatial", "--out", str(out), "--tasks", "0",
            "--selection-init-states", "2", "--held-out-init-states", "1", "--max-steps", "2", "--device", "cpu"]
    result = CliRunner().invoke(cli.app, args)
    assert result.exit_code == 0, result.output
    report = json.loads((out / "selection.json").read_text())
    assert [Path(p) for p in report["candidates"].values()] == [s.resolve() for s in steps]
    [stage] = report["stages"]  # two candidates: one stage, on init states 0 and 1
    assert stage["init_states"] == [0, 1] and all(c["episodes"] == 2 for c in stage["played"].values())
    assert report["chosen"]["checkpoint"] == str(steps[1].resolve())  # random policies tie at 0: the later
    assert report["held_out"] == {"successes": 0, "episodes": 1} and report["held_out_rate"] == 0.0
    assert report["selection"]["episodes"] == 2 and report["paper_aggregate"] == 0.0
    held = [json.loads(line) for line in (out / "held_out" / "c01_step_00000002" / "results.jsonl").open()]
    assert [r["init_index"] for r in held] == [2]  # after the selection's init states

    results = sorted(out.rglob("results.jsonl"))
    before = {p: p.read_text() for p in results}
    again = CliRunner().invoke(cli.app, args)
    assert again.exit_code != 0 and "--resume" in again.output
    resumed = CliRunner().invoke(cli.app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert {p: p.read_text() for p in sorted(out.rglob("results.jsonl"))} == before  # nothing rerun
    assert json.loads((out / "selection.json").read_text()) == report
