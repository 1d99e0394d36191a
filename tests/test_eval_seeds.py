"""`worlddit compare-seeds`: an ablation's two arms over several training seeds, pooled and against the spread
between seeds. No simulator: eval folders and run folders written as `eval` and `train` write them."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from cli import app
from common.errors import ConfigError
from evaluation.results import RESULTS, SETTINGS, SUMMARY, EpisodeResult, ResultsLog, plan_episodes, summarize
from evaluation.seeds import compare_arms, load_arm
from training.metrics_log import METRICS
from training.trainer import TRAIN_CONFIG
from test_eval_units import TASKS


def seed_run(root, arm, seed, successes, val_losses=(0.2, 0.05), first_init=40, episodes=10, finished=None):
    """ROOT/ARM-seedS/: a run folder (its train_config.json and metrics.jsonl) and its eval_heldout folder, the
    first `successes` episodes of each task succeeding (an int: task 0 alone; a tuple: one count per task of
    TASKS); `finished` episodes of the plan (all by default) have run."""
    per_task = (successes,) if isinstance(successes, int) else successes
    run = root / f"{arm}-seed{seed}"
    (run / "checkpoints" / "last").mkdir(parents=True)
    (run / TRAIN_CONFIG).write_text(json.dumps({"seed": seed}))
    rows = [{"step": 500 * (i + 1), "val_loss_action": v, "val_loss": 2 * v} for i, v in enumerate(val_losses)]
    (run / METRICS).write_text("".join(json.dumps(row) + "\n" for row in [{"step": 10, "loss": 1.0}, *rows]))
    tasks = TASKS[:len(per_task)]
    plan = plan_episodes("libero_spatial", tasks, first_init=first_init, count=episodes)
    won = {t.index: n for t, n in zip(tasks, per_task)}
    results = [EpisodeResult("libero_spatial", e.task, e.task_name, e.init_index,
                             e.init_index - first_init < won[e.task], 100, 1.0) for e in plan][:finished]
    folder = run / "eval_heldout"
    folder.mkdir()
    log = ResultsLog(folder / RESULTS)
    for r in results:
        log.append(r)
    (folder / SUMMARY).write_text(json.dumps(summarize(plan, results)))
    (folder / SETTINGS).write_text(json.dumps({"checkpoint": str((run / "checkpoints" / "last").resolve())}))
    return folder


def test_an_arm_is_its_seeds_pooled_with_their_losses(tmp_path):
    for seed, successes in enumerate((2, 3, 2)):
        seed_run(tmp_path, "action-only", seed, successes, val_losses=(0.3, 0.1 + seed / 100))
    arm = load_arm(str(tmp_path / "action-only-seed*" / "eval_heldout"))
    assert [(r.seed, r.successes, r.episodes) for r in arm] == [(0, 2, 10), (1, 3, 10), (2, 2, 10)]
    assert [r.val_action_loss for r in arm] == pytest.approx([0.10, 0.11, 0.12])  # the last validation row's


def test_a_moved_run_is_found_around_its_eval_folder(tmp_path):
    """An ablation's runs kept elsewhere (results/): each eval folder's settings name a checkpoint that is gone,
    and the run is the folder that holds the eval folder."""
    seed_run(tmp_path / "made", "world", 3, 4, val_losses=(0.3, 0.07))
    (tmp_path / "made" / "world-seed3").rename(tmp_path / "kept")
    [run] = load_arm(str(tmp_path / "kept" / "eval_heldout"))
    assert (run.seed, run.successes, run.val_action_loss) == (3, 4, pytest.approx(0.07))
    (tmp_path / "kept" / METRICS).unlink()
    [run] = load_arm(str(tmp_path / "kept" / "eval_heldout"))
    assert (run.seed, run.val_action_loss) == (None, None)


def test_a_difference_is_claimed_only_beyond_the_seed_spread(tmp_path):
    for seed, (world, action_only) in enumerate(((8, 2), (9, 3), (7, 2))):
        seed_run(tmp_path, "world", seed, world)
        seed_run(tmp_path, "action-only", seed, action_only)
    seed_run(tmp_path, "wide", 0, 9)
    seed_run(tmp_path, "wide", 1, 1)  # one seed far below: the ranges overlap
    world, action_only, wide = (load_arm(str(tmp_path / f"{a}-seed*" / "eval_heldout"))
                                for a in ("world", "action-only", "wide"))
    apart = compare_arms(action_only, world)
    assert apart["pooled"] == [(7, 30), (24, 30)] and apart["seed_ranges"] == [(0.2, 0.3), (0.7, 0.9)]
    assert apart["difference"] == pytest.approx(17 / 30) and apart["difference_95"][0] > 0
    assert apart["seed_ranges_apart"] and apart["beyond_noise"]
    overlapping = compare_arms(action_only, wide)  # pooled 10/20 against 7/30, seeds 10..90% against 20..30%
    assert not overlapping["seed_ranges_apart"] and not overlapping["beyond_noise"]
    output = CliRunner().invoke(app, ["compare-seeds", str(tmp_path / "action-only-seed*" / "eval_heldout"),
                                      str(tmp_path / "world-seed*" / "eval_heldout")]).output
    assert "B - A = +56.7 points pooled" in output and "beyond noise" in output and "apart" in output
    assert apart["seed_p"] == pytest.approx(2 / 20) and apart["seed_p_floor"] == pytest.approx(2 / 20)
    assert "permutation p = 0.1 on the mean seed rates (3 against 3 seeds: no p below 0.1)" in output
    assert " 24/30 " in output and "0.0500" in output  # the pooled row, a seed's last val action loss


def test_a_multi_task_arm_is_compared_on_one_task(tmp_path):
    """Two tasks of one policy: the arms differ on task 3 (apart) and not on task 0, which the pool of both
    hides in part; a task the folders do not hold is refused."""
    for seed, (world, action_only) in enumerate((((5, 9), (5, 2)), ((6, 8), (6, 3)))):
        seed_run(tmp_path, "world", seed, world)
        seed_run(tmp_path, "action-only", seed, action_only)
    pattern = {a: str(tmp_path / f"{a}-seed*" / "eval_heldout") for a in ("world", "action-only")}
    pooled, task0, task3 = (compare_arms(load_arm(pattern["action-only"], t), load_arm(pattern["world"], t))
                            for t in (None, 0, 3))
    assert pooled["pooled"] == [(16, 40), (28, 40)]
    assert task0["pooled"] == [(11, 20), (11, 20)] and task0["difference"] == 0 and not task0["beyond_noise"]
    assert task3["pooled"] == [(5, 20), (17, 20)] and task3["seed_ranges"] == [(0.2, 0.3), (0.8, 0.9)]
    assert task3["beyond_noise"]
    output = CliRunner().invoke(app, ["compare-seeds", pattern["action-only"], pattern["world"], "--task", "3"]).output
    assert "B - A = +60.0 points pooled" in output and "(task 3 only)" in output
    with pytest.raises(ConfigError, match="no episode of task 5 .it holds tasks 0, 3."):
        load_arm(pattern["world"], 5)


def test_one_seed_per_arm_claims_nothing(tmp_path):
    """10/10 against 2/10 excludes 0 by far, but one run per arm has no seed spread to weigh it against."""
    seed_run(tmp_path, "world", 0, 10)
    seed_run(tmp_path, "action-only", 0, 2)
    world, action_only = (load_arm(str(tmp_path / f"{a}-seed*" / "eval_heldout")) for a in ("world", "action-only"))
    single = compare_arms(action_only, world)
    assert single["difference_95"][0] > 0 and single["seed_ranges_apart"]
    assert not single["enough_seeds"] and not single["beyond_noise"]
    output = CliRunner().invoke(app, ["compare-seeds", str(tmp_path / "action-only-seed*" / "eval_heldout"),
                                      str(tmp_path / "world-seed*" / "eval_heldout")]).output
    assert "within noise" in output and "no claim below 2 seeds per arm" in output


def test_an_arm_of_unlike_or_unfinished_evaluations_is_refused(tmp_path):
    seed_run(tmp_path, "mixed", 0, 5)
    seed_run(tmp_path, "mixed", 1, 5, first_init=0)  # other init states: not the same test
    with pytest.raises(ConfigError, match="different suites, goals or episodes"):
        load_arm(str(tmp_path / "mixed-seed*" / "eval_heldout"))
    seed_run(tmp_path, "cut", 0, 5, finished=6)
    with pytest.raises(ConfigError, match="not a finished evaluation"):
        load_arm(str(tmp_path / "cut-seed0" / "eval_heldout"))
    with pytest.raises(ConfigError, match="matches no eval folder"):
        load_arm(str(tmp_path / "none-seed*"))


def test_arms_counting_other_goals_are_refused(tmp_path):
    """An `eval --instruct-as` run counts another task's goal in every row: not the same test as a plain one's,
    neither within an arm nor across the two."""
    for seed in (0, 1):
        seed_run(tmp_path, "world", seed, 5)
        folder = seed_run(tmp_path, "swap", seed, 5)
        summary = json.loads((folder / SUMMARY).read_text())
        (folder / SUMMARY).write_text(json.dumps({**summary, "success_is_goal_of": 1}))
    world, swap = (load_arm(str(tmp_path / f"{a}-seed*" / "eval_heldout")) for a in ("world", "swap"))
    assert compare_arms(swap, swap)["pooled"] == [(10, 20), (10, 20)]
    with pytest.raises(ConfigError, match="different suites or count different goals .libero_spatial, "
                                          "libero_spatial counting task 1's goal."):
        compare_arms(world, swap)
    (tmp_path / "world-seed1").rename(tmp_path / "swap-seed2")
    with pytest.raises(ConfigError, match="different suites, goals or episodes"):
        load_arm(str(tmp_path / "swap-seed*" / "eval_heldout"))
