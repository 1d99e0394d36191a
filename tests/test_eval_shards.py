"""An evaluation split across machines (`eval --shard I/N`) and joined again (`eval-merge`): the split, and every
refusal of folders that are not the complete, disjoint shards of one run. No simulator episodes (the merge of
real shards, against an unsharded run, is in test_eval_sim.py)."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest
import typer

from cli import _shard
from common.errors import ConfigError
from evaluation.language_probe import GOALS, LANGUAGE_SUMMARY, GoalLog, InstructionProbe, read_goals, summarize_goals
from evaluation.merge import ShardMismatch, merge_shards
from evaluation.results import EpisodeResult, ResultsLog, plan_episodes, shard, summarize
from evaluation.runner import plan_of
from test_eval_units import TASKS

SETTINGS = {"suite": "libero_spatial", "tasks": [0, 2], "first_init": 3, "episodes_per_task": 5,
            "weights_sha256": "ab12", "max_steps": 220, "ensemble_k": 0.01, "seed": 0, "shard_count": 2}
SIMULATOR = {"versions": {"mujoco": "3.3.7"}, "drift": []}


def test_machine_shards_compose_with_torchrun_ranks():
    plan = plan_episodes("libero_spatial", TASKS, first_init=0, count=7)
    parts = [shard(shard(plan, i, 3), rank, 2) for i in range(3) for rank in range(2)]
    keys = [e.key for part in parts for e in part]
    assert sorted(keys) == sorted(e.key for e in plan) and len(keys) == len(plan)  # each episode exactly once
    assert [e.init_index for e in shard(plan, 1, 3)][:3] == [1, 4, 0]  # every N-th, across tasks
    assert max(map(len, parts)) - min(map(len, parts)) <= 1


@pytest.mark.parametrize("text", ["2/2", "a/3", "3", "-1/2", "1/0"])
def test_shard_option_refuses_what_is_not_i_of_n(text):
    with pytest.raises(typer.BadParameter, match="I counts from 0"):
        _shard(text)


def test_shard_option_reads_i_of_n():
    assert _shard("0/4") == (0, 4) and _shard("3/4") == (3, 4) and _shard(None) is None


def _write_shard(folder, index, settings=SETTINGS, simulator=SIMULATOR, skip=(), extra=(), torch_threads=None):
    """A finished shard folder as `eval --shard index/N` leaves it, episode i succeeding when i is even."""
    settings = {**settings, "shard_index": index}
    plan = shard(plan_of(settings), index, settings["shard_count"])
    results = [EpisodeResult.of(e, e.init_index % 2 == 0, 7, 1.0, actions=f"{e.task}{e.init_index}",
                                torch_threads=torch_threads) for e in plan if e.key not in skip] + list(extra)
    folder.mkdir(parents=True)
    (folder / "eval_config.json").write_text(json.dumps(settings))
    log = ResultsLog(folder / "results.jsonl")
    for r in results:
        log.append(r)
    (folder / "summary.json").write_text(json.dumps(summarize(plan, results) | {"simulator": simulator}))
    return results


def test_merged_shards_are_the_run_they_split(tmp_path):
    results = [r for i in (1, 0) for r in _write_shard(tmp_path / f"s{i}", i)]
    summary = merge_shards([tmp_path / "s1", tmp_path / "s0"], tmp_path / "merged")
    plan = plan_of({**SETTINGS, "shard_index": 0})
    written = json.loads((tmp_path / "merged" / "summary.json").read_text())
    assert written == json.loads(json.dumps(summarize(plan, results) | {"simulator": SIMULATOR}))
    merged = ResultsLog(tmp_path / "merged" / "results.jsonl").read()
    assert [r.key for r in merged] == [e.key for e in plan]  # in plan order, as one run's would be
    assert summary["complete"] and summary["episodes"] == 10 and "shard" not in summary
    config = json.loads((tmp_path / "merged" / "eval_config.json").read_text())
    assert (config["shard_index"], config["shard_count"]) == (0, 1)
    assert config["merged_from"] == [str(tmp_path / "s1"), str(tmp_path / "s0")]


def test_merged_lines_carry_each_shards_thread_count(tmp_path):
    """A shard from before each episode recorded its torch thread count gives its eval_config.json count to its
    own lines; the merged eval_config.json holds none, whichever shard is named first."""
    _write_shard(tmp_path / "old1", 0, {**SETTINGS, "torch_threads": 1})
    _write_shard(tmp_path / "old2", 1, {**SETTINGS, "torch_threads": 2})
    _write_shard(tmp_path / "new2", 1, torch_threads=2)
    plan = plan_of({**SETTINGS, "shard_index": 0})
    expected = {e.key: 1 + i for i in (0, 1) for e in shard(plan, i, 2)}
    for names in (["old2", "old1"], ["new2", "old1"], ["old1", "new2"]):
        out = tmp_path / "+".join(names)
        merge_shards([tmp_path / n for n in names], out)
        assert {r.key: r.torch_threads for r in ResultsLog(out / "results.jsonl").read()} == expected, names
        assert "torch_threads" not in json.loads((out / "eval_config.json").read_text())


def test_merge_refuses_shards_of_other_settings(tmp_path):
    _write_shard(tmp_path / "s0", 0)
    _write_shard(tmp_path / "s1", 1, settings={**SETTINGS, "weights_sha256": "cd34", "max_steps": 100})
    with pytest.raises(ShardMismatch, match=r"s1 is not a shard of .*s0 \(max_steps: recorded 220, now 100; "
                                            r"weights_sha256: recorded 'ab12', now 'cd34'\)"):
        merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged")


def test_merge_refuses_a_repeated_or_missing_shard(tmp_path):
    _write_shard(tmp_path / "s0", 0)
    _write_shard(tmp_path / "again", 0)
    with pytest.raises(ShardMismatch, match=r"shards repeated: 0/2"):
        merge_shards([tmp_path / "s0", tmp_path / "again"], tmp_path / "merged")
    with pytest.raises(ShardMismatch, match=r"shards missing: 1/2 \(give each of 0..1 once\)"):
        merge_shards([tmp_path / "s0"], tmp_path / "merged")
    assert not (tmp_path / "merged").exists()


def test_merge_refuses_missing_and_overlapping_episodes(tmp_path):
    plan = plan_of({**SETTINGS, "shard_index": 0})
    _write_shard(tmp_path / "s0", 0)
    _write_shard(tmp_path / "s1", 1, skip={plan[1].key, plan[3].key})
    with pytest.raises(ShardMismatch, match=r"2 planned episodes have no result \(libero_spatial task 0 init state "
                                            r"4, libero_spatial task 0 init state 6\).*--resume"):
        merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged")
    stray = EpisodeResult.of(plan[0], True, 3, 1.0)  # shard 0's episode, also in shard 1's folder
    _write_shard(tmp_path / "t0", 0)
    _write_shard(tmp_path / "t1", 1, extra=[stray])
    with pytest.raises(ShardMismatch, match=r"episode libero_spatial task 0 init state 3 is in both .*t0 and .*t1"):
        merge_shards([tmp_path / "t0", tmp_path / "t1"], tmp_path / "merged")


def test_merge_refuses_shards_run_on_other_simulators_and_a_used_out(tmp_path):
    _write_shard(tmp_path / "s0", 0)
    _write_shard(tmp_path / "s1", 1, simulator={"versions": {"mujoco": "3.5.0"}, "drift": []})
    with pytest.raises(ShardMismatch, match="ran on different simulators"):
        merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged")
    with pytest.raises(ConfigError, match="not the folder of a finished `worlddit eval`"):
        merge_shards([tmp_path / "s0", tmp_path / "nowhere"], tmp_path / "merged")
    with pytest.raises(ConfigError, match="already holds results"):
        merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "s0")


def _write_goals(folder, index, settings, extra=()):
    """The shard's goals.jsonl as the probe's GoalLog writes it: goal 0 held when the init state is even, else 2."""
    for e in [*shard(plan_of(settings), index, settings["shard_count"]), *extra]:
        log = GoalLog(folder / GOALS, e)
        log.record(3, {"goals_held": [0] if e.init_index % 2 == 0 else [2]}, None, None)
        log.finish(7, None, "done")


def test_merged_probe_shards_keep_every_episodes_goals(tmp_path):
    probe = InstructionProbe(zero_text=True, score_tasks=[0, 2])
    settings = {**SETTINGS, "probe": asdict(probe)}
    for i in (0, 1):
        _write_shard(tmp_path / f"s{i}", i, settings=settings)
        _write_goals(tmp_path / f"s{i}", i, {**settings, "shard_index": i})
    summary = merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged")
    plan = plan_of(settings)
    goals = read_goals(tmp_path / "merged" / GOALS)
    assert list(goals) == [(e.task, e.init_index) for e in plan]  # in plan order, one line each
    written = json.loads((tmp_path / "merged" / LANGUAGE_SUMMARY).read_text())
    expected = {"probe": "text tokens zeroed", "tasks": summarize_goals(plan, goals, probe.goal_tasks)}
    assert written == json.loads(json.dumps(summary["probe"])) == json.loads(json.dumps(expected))
    assert [{t: r["successes"] for t, r in row["rates"].items()} for row in written["tasks"]] == [
        {"0": 2, "2": 3}, {"0": 2, "2": 3}]  # init states 3..7 of tasks 0 and 2: two even, three odd

    assert "success_is_goal_of" not in summary  # the probe scored each task's own goal

    _write_goals(tmp_path / "s1", 1, {**settings, "shard_index": 1}, extra=plan[:1])  # shard 0's episode too
    with pytest.raises(ShardMismatch, match=r"goals of task 0 init state 3 are in both .*s0 and .*s1"):
        merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "again")
    assert not (tmp_path / "again").exists()  # refused before anything is written: the same --out can be retried


def test_probe_shards_without_their_goals_are_refused(tmp_path):
    """A shard copied without its goals.jsonl would drop its episodes from the language summary unnoticed."""
    settings = {**SETTINGS, "probe": asdict(InstructionProbe(zero_text=True))}
    for i in (0, 1):
        _write_shard(tmp_path / f"s{i}", i, settings=settings)
    _write_goals(tmp_path / "s0", 0, {**settings, "shard_index": 0})
    with pytest.raises(ShardMismatch, match=r"5 planned episodes have a result but no goals line \(task 0 init "
                                            r"state 4, task 0 init state 6, task 2 init state 3 and 2 more\)"):
        merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged")
    assert not (tmp_path / "merged").exists()


def test_merged_swap_shards_say_whose_goal_success_counts(tmp_path):
    settings = {**SETTINGS, "probe": asdict(InstructionProbe(instruct_as=1, score_tasks=[0, 2]))}
    for i in (0, 1):
        _write_shard(tmp_path / f"s{i}", i, settings=settings)
        _write_goals(tmp_path / f"s{i}", i, {**settings, "shard_index": i})
    merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged")
    assert json.loads((tmp_path / "merged" / "summary.json").read_text())["success_is_goal_of"] == 1


def test_probe_settings_recorded_without_a_later_field_merge_with_new_ones(tmp_path):
    """A shard whose eval_config.json predates a probe field (here trained_words) is the same evaluation as one
    that records the field at its default; a field this version does not know is refused in one line."""
    probe = asdict(InstructionProbe(zero_text=True, score_tasks=[0, 2]))
    older = {k: v for k, v in probe.items() if k != "trained_words"}
    for i, recorded in enumerate((older, probe)):
        _write_shard(tmp_path / f"s{i}", i, settings={**SETTINGS, "probe": recorded})
        _write_goals(tmp_path / f"s{i}", i, {**SETTINGS, "probe": recorded, "shard_index": i})
    merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged")
    settings = json.loads((tmp_path / "merged" / "eval_config.json").read_text())
    assert settings["probe"] == probe
    (tmp_path / "s0" / "eval_config.json").write_text(json.dumps({**SETTINGS, "shard_index": 0,
                                                                  "probe": {**probe, "louder": True}}))
    with pytest.raises(ConfigError, match=r"probe settings \['louder'\] are unknown"):
        merge_shards([tmp_path / "s0", tmp_path / "s1"], tmp_path / "again")
