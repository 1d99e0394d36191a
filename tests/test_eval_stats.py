"""The evaluator's statistics against published values, the intervals in summaries and selection reports, and
`worlddit compare`. No simulator."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from cli import app
from common.errors import ConfigError
from evaluation.compare import compare, format_comparison, load_result
from evaluation.results import EpisodeResult, ResultsLog, format_table, plan_episodes, summarize
from evaluation.selection import format_report
from evaluation.stats import difference_interval, fisher_exact, holm, mcnemar_exact, permutation_test, wilson_interval
from test_eval_units import TASKS


# ---- the statistics, against known values ----------------------------------------------------------------
def test_wilson_interval_known_values():
    assert wilson_interval(7, 10) == pytest.approx((0.3968, 0.8922), abs=1e-4)
    lo, hi = wilson_interval(0, 10)  # all failures: not the point [0, 0] the normal approximation gives
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(50, 50)
    assert lo == pytest.approx(0.9287, abs=1e-4) and hi == 1.0
    assert wilson_interval(0, 0) is None
    assert wilson_interval(450, 500) == pytest.approx((0.8706, 0.9233), abs=1e-4)


def test_fisher_exact_known_values():
    assert fisher_exact(3, 4, 1, 4) == pytest.approx(0.4857, abs=1e-4)  # Fisher's tea tasting, two-sided
    assert fisher_exact(1, 4, 3, 4) == pytest.approx(0.4857, abs=1e-4)  # symmetric in A and B
    assert fisher_exact(1, 10, 11, 14) == pytest.approx(0.002759, rel=1e-3)  # the textbook [[1, 9], [11, 3]]
    assert fisher_exact(5, 10, 5, 10) == 1.0
    assert fisher_exact(0, 10, 10, 10) == pytest.approx(2 / 184756)  # 2 / C(20, 10): the two extreme tables
    assert fisher_exact(450, 500, 420, 500) == pytest.approx(0.006227, rel=1e-3)  # large counts stay exact
    with pytest.raises(ValueError, match="outside"):
        fisher_exact(11, 10, 0, 10)


def test_mcnemar_exact_known_values():
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(1, 1) == 1.0  # no discordant evidence either way
    assert mcnemar_exact(0, 6) == pytest.approx(2 / 64) and mcnemar_exact(6, 0) == mcnemar_exact(0, 6)
    assert mcnemar_exact(2, 10) == pytest.approx(0.03857, abs=1e-5)  # 2 * P(Binomial(12, 1/2) <= 2) = 158 / 4096
    assert mcnemar_exact(0, 5) == pytest.approx(0.0625) and mcnemar_exact(0, 5) > 0.05  # five of five: not enough
    with pytest.raises(ValueError, match="negative"):
        mcnemar_exact(-1, 3)


def test_permutation_test_counts_the_splits_of_the_runs():
    # 3 against 3 runs, fully apart: of the C(6, 3) = 20 splits only this one and its mirror are as far apart
    assert permutation_test([0.2, 0.3, 0.2], [0.8, 0.9, 0.7]) == (pytest.approx(2 / 20), pytest.approx(2 / 20))
    # 4 against 4, apart: 2 of 70; 3 against 4: the single most extreme of 35 splits
    assert permutation_test([0.2, 0.3, 0.2, 0.25], [0.8, 0.9, 0.7, 0.75])[0] == pytest.approx(2 / 70)
    assert permutation_test([0.1, 0.2, 0.3], [0.7, 0.8, 0.9, 1.0]) == (pytest.approx(1 / 35), pytest.approx(1 / 35))
    # [0, 1] against [1, 0.5] (means 0.5 and 0.75): the 6 splits' gaps are 0.25 (four) and 0.75 (two), none nearer 0
    assert permutation_test([0.0, 1.0], [1.0, 0.5])[0] == pytest.approx(1.0)
    assert permutation_test([0.5, 0.5], [0.5, 0.5]) == (1.0, pytest.approx(2 / 6))  # no difference at all
    assert permutation_test([1.0], [0.0]) == (1.0, 1.0)  # one run each: nothing to permute against
    # 20 seeds per arm: C(40, 20) = 1.4e11 splits, counted by their sums, not listed
    assert permutation_test([0.1] * 20, [0.9] * 20)[0] == pytest.approx(2 / math.comb(40, 20))
    with pytest.raises(ValueError, match="at least one value"):
        permutation_test([], [0.5])


def test_newcombe_difference_interval_and_holm():
    assert difference_interval(48, 80, 56, 70) == pytest.approx((0.0524, 0.3339), abs=1e-4)  # Newcombe 1998
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5, 0.9]) == [pytest.approx(1.0), pytest.approx(1.0)]  # capped at 1


# ---- intervals in the summary and the selection report ---------------------------------------------------
def _result(task, init, success):
    return EpisodeResult("libero_spatial", task, f"t{task}", init, success, 10, 1.5)


def _summary(successes_per_task: dict[int, int], episodes: int) -> dict:
    plan = plan_episodes("libero_spatial", TASKS, first_init=0, count=episodes)
    return summarize(plan, [_result(t, i, i < successes_per_task[t]) for t in (0, 3) for i in range(episodes)])


def test_summary_gives_each_rate_its_wilson_interval():
    s = _summary({0: 7, 3: 3}, episodes=10)
    t0, t3 = s["tasks"]
    assert t0["wilson95"] == pytest.approx((0.3968, 0.8922), abs=1e-4)
    assert t3["wilson95"] == pytest.approx((0.1078, 0.6032), abs=1e-4)
    assert s["mean_success_rate"] == 0.5 and s["wilson95"] == pytest.approx(wilson_interval(10, 20))
    table = format_table(s)
    assert "70.0% [39.7,  89.2]" in table and "mean success 50.0% (95% interval 29.9..70.1%)" in table
    empty = summarize(plan_episodes("libero_spatial", TASKS, 0, 2), [])
    assert empty["wilson95"] is None and empty["tasks"][0]["wilson95"] is None
    assert "mean success -" in format_table(empty)


def test_selection_report_prints_intervals_and_the_held_out_tasks():
    report = {"suite": "libero_spatial", "candidates": {"c00_a": "a", "c01_b": "b"},
              "stages": [{"init_states": [0, 1], "played": {"c00_a": {"successes": 1, "episodes": 2},
                                                            "c01_b": {"successes": 2, "episodes": 2}},
                          "kept": ["c01_b"]}],
              "chosen": {"name": "c01_b", "checkpoint": "b"}, "selection": {"successes": 2, "episodes": 2},
              "held_out": {"successes": 7, "episodes": 10},
              "held_out_tasks": [{"task": 0, "task_name": "t0", "successes": 7, "episodes": 10}]}
    text = format_report(report)
    assert "held-out success 7/10 ( 70.0% [39.7,  89.2])" in text
    assert "held-out task  0: 7/10 ( 70.0% [39.7,  89.2])  t0" in text
    assert "c01_b 2/2 (100.0% [34.2, 100.0])" in text


# ---- compare ---------------------------------------------------------------------------------------------
def test_compare_tests_each_task_and_the_pooled_rate():
    a, b = _summary({0: 10, 3: 45}, episodes=50), _summary({0: 40, 3: 44}, episodes=50)
    result = compare(a, b)
    t0, t3 = result["tasks"]
    assert t0["difference"] == pytest.approx(0.6) and t0["p"] == pytest.approx(fisher_exact(10, 50, 40, 50))
    assert t0["p_holm"] == pytest.approx(2 * t0["p"]) and t0["p_holm"] < 0.05
    assert t3["p"] > 0.5 and t3["p_holm"] == pytest.approx(t3["p"])  # step-down: the larger p is not multiplied
    overall = result["overall"]
    assert overall["a"] == [55, 100] and overall["b"] == [84, 100] and overall["p"] < 1e-4
    text = format_comparison(result, "A.dir", "B.dir")
    assert "overall: B - A = +29.0 points" in text and "beyond noise: B is better" in text
    assert "tasks beyond noise (*, Holm-adjusted p < 0.05): 0 (beyond noise: B is better" in text

    same = format_comparison(compare(a, _summary({0: 12, 3: 44}, episodes=50)), "A", "B")
    assert "within noise" in same and "tasks beyond noise (*, Holm-adjusted p < 0.05): none" in same


def test_compare_refuses_other_suites_and_names_tasks_only_one_holds():
    a = _summary({0: 5, 3: 5}, episodes=10)
    b = {**a, "tasks": a["tasks"][:1], "complete": False, "episodes": 10, "errors": 2}
    text = format_comparison(compare(a, b), "A", "B")
    assert "only A holds tasks 3" in text
    assert "B: 10/20 planned episodes finished; 2 ended in an error, counted as failures" in text
    assert "A: " not in text.split("only A")[1]  # A is complete and error-free: no caveat
    with pytest.raises(ConfigError, match="different suites"):
        compare(a, {**a, "suite": "libero_goal"})
    swap = {**a, "success_is_goal_of": 1}  # `eval --instruct-as 1`: every row counts task 1's goal
    with pytest.raises(ConfigError, match=r"different goals \(A: each task's own, B: task 1's in every task "
                                          r"\(eval --instruct-as 1\)\)"):
        compare(a, swap)
    assert compare(swap, swap)["overall"]["p"] == pytest.approx(1.0)


def test_compare_cli_reads_eval_folders_and_summary_files(tmp_path):
    for name, successes in (("a", {0: 2, 3: 3}), ("b", {0: 9, 3: 10})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(_summary(successes, episodes=10)))
    result = CliRunner().invoke(app, ["compare", str(tmp_path / "a"), str(tmp_path / "b" / "summary.json")])
    assert result.exit_code == 0, result.output
    assert "B - A = +70.0 points" in result.output and "beyond noise: B is better" in result.output
    with pytest.raises(ConfigError, match="no summary.json"):
        load_result(tmp_path / "missing")
    result = CliRunner().invoke(app, ["compare", str(tmp_path / "a"), str(tmp_path / "nowhere")])
    assert result.exit_code == 1 and "worlddit: error:" in result.output and "no summary.json" in result.output
    # a swap run whose summary does not say whose goal it counts: its eval_config.json's probe says it
    (tmp_path / "b" / "eval_config.json").write_text(json.dumps({"probe": {"instruct_as": 1, "zero_text": False}}))
    assert load_result(tmp_path / "b")[0]["success_is_goal_of"] == 1
    assert "success_is_goal_of" not in load_result(tmp_path / "a")[0]
    result = CliRunner().invoke(app, ["compare", str(tmp_path / "a"), str(tmp_path / "b")])
    assert result.exit_code == 1 and "results count different goals" in result.output, result.output


def _lerobot_eval_info(successes_per_task: dict[int, list[bool]], suite: str = "libero_spatial") -> dict:
    """eval_info.json as lerobot-eval 0.6.1 writes it (lerobot.scripts.lerobot_eval.eval_main)."""
    def metrics(successes):
        return {"sum_rewards": [float(s) for s in successes], "max_rewards": [float(s) for s in successes],
                "successes": successes, "video_paths": [], "predicted_video_paths": []}
    n = sum(len(s) for s in successes_per_task.values())
    return {"per_task": [{"task_group": suite, "task_id": t, "metrics": metrics(s)}
                         for t, s in successes_per_task.items()],
            "per_group": {suite: {"pc_success": 0.0, "n_episodes": n}}, "overall": {"pc_success": 0.0, "n_episodes": n}}


def test_compare_sets_a_lerobot_eval_beside_an_eval_folder_episode_by_episode(tmp_path):
    ours = {0: [i not in (2, 7) for i in range(10)], 3: [i < 4 for i in range(10)]}
    theirs = {0: [i not in (2, 5) for i in range(10)], 3: [i < 4 for i in range(10)]}
    plan = plan_episodes("libero_spatial", TASKS, first_init=0, count=10)
    results = [_result(e.task, e.init_index, ours[e.task][e.init_index]) for e in plan]
    (tmp_path / "ours").mkdir()
    (tmp_path / "ours" / "summary.json").write_text(json.dumps(summarize(plan, results)))
    log = ResultsLog(tmp_path / "ours" / "results.jsonl")
    for r in results:
        log.append(r)
    (tmp_path / "lerobot").mkdir()
    (tmp_path / "lerobot" / "eval_info.json").write_text(json.dumps(_lerobot_eval_info(theirs)))

    summary, outcomes = load_result(tmp_path / "lerobot")
    assert [(row["task"], row["successes"], row["episodes"]) for row in summary["tasks"]] == [(0, 8, 10), (3, 4, 10)]
    assert summary["tasks"][0]["task_name"].startswith("pick_up_the_black_bowl_between_the_plate_and_the_ramekin")
    assert outcomes[0, 5] is False and outcomes[0, 7] is True and len(outcomes) == 20
    result = CliRunner().invoke(app, ["compare", str(tmp_path / "ours"), str(tmp_path / "lerobot")])
    assert result.exit_code == 0, result.output
    assert "B - A = +0.0 points" in result.output and "within noise" in result.output
    assert ("episode by episode: 18 of the 20 (task, init state) episodes both ran have the same outcome; paired "
            "(McNemar exact, 1 won by A alone, 1 by B alone): within noise (p = 1 >= 0.05)") in result.output
    assert "task 0 init state 5: A success, B failure" in result.output
    assert "task 0 init state 7: A failure, B success" in result.output

    summary_only = compare(*(load_result(tmp_path / "ours" / "summary.json")[0], summary))
    assert summary_only["episodes"] is None  # outcomes only where both sides hold them


def test_a_lerobot_eval_of_several_suites_or_unknown_tasks_is_refused(tmp_path):
    info = _lerobot_eval_info({0: [True]})
    info["per_task"].append({**info["per_task"][0], "task_group": "libero_goal"})
    (tmp_path / "eval_info.json").write_text(json.dumps(info))
    with pytest.raises(ConfigError, match="holds 2 suites"):
        load_result(tmp_path)
    (tmp_path / "eval_info.json").write_text(json.dumps(_lerobot_eval_info({10: [True]})))
    with pytest.raises(ConfigError, match="libero_spatial has no task 10"):
        load_result(tmp_path)
    (tmp_path / "eval_info.json").write_text(json.dumps({"overall": {}}))
    with pytest.raises(ConfigError, match="not a lerobot-eval eval_info.json"):
        load_result(tmp_path / "eval_info.json")


def test_result_files_that_are_no_json_object_or_too_large_are_refused_in_one_line(tmp_path):
    from common.files import read_json_object

    (tmp_path / "summary.json").write_text("[1, 2]")
    with pytest.raises(ConfigError, match="a JSON list, expected an object"):
        load_result(tmp_path)
    (tmp_path / "summary.json").write_text("{not json")
    result = CliRunner().invoke(app, ["compare", str(tmp_path), str(tmp_path)])
    assert result.exit_code == 1 and "not readable as JSON" in result.output and "Traceback" not in result.output
    (tmp_path / "summary.json").write_text(json.dumps({"suite": "x" * 100}))
    with pytest.raises(ConfigError, match="more than the 64 a JSON record"):
        read_json_object(tmp_path / "summary.json", max_bytes=64)
