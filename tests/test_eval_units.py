"""Stage three without the simulator: ensembling arithmetic, results log / summary / resume guard, the
agent's history and batching, and the episode loop over worker processes (with a fake environment)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from common.errors import ConfigError
from evaluation.agent import Agent
from evaluation.ensemble import TemporalEnsembler, binarize_gripper
from evaluation.language_probe import InstructionProbe
from evaluation.results import Episode, EpisodeResult, ResultsLog, format_table, plan_episodes, shard, summarize
from evaluation.runner import _check_out_dir, run_episodes
from evaluation.workers import EnvPool


# ---- temporal ensembling ---------------------------------------------------------------------------------
def test_single_prediction_is_returned_as_is():
    ens = TemporalEnsembler(k=0.01)
    ens.add(0, np.array([[1.0, 2.0], [3.0, 4.0]]))
    np.testing.assert_allclose(ens.action(0), [1.0, 2.0])
    np.testing.assert_allclose(ens.action(1), [3.0, 4.0])


def test_weights_favor_the_oldest_prediction():
    # k = ln 2: weights 1, 1/2, 1/4 for the oldest, middle, newest prediction of a step.
    ens = TemporalEnsembler(k=math.log(2))
    ens.add(0, np.array([[0.0], [10.0], [20.0]]))   # covers steps 0..2
    ens.add(1, np.array([[40.0], [50.0], [60.0]]))  # covers steps 1..3
    ens.add(2, np.array([[80.0], [90.0], [99.0]]))  # covers steps 2..4
    assert ens.action(2)[0] == pytest.approx((1 * 20 + 0.5 * 50 + 0.25 * 80) / 1.75)  # = 37.142857...
    assert ens.action(3)[0] == pytest.approx((1 * 60 + 0.5 * 90) / 1.5)  # = 70; chunk 0 has ended
    assert ens.action(4)[0] == pytest.approx(99.0)


def test_default_k_with_the_protocol_schedule():
    # Predict 7, execute 3: step 3 sees chunk@0[3] = 1 (oldest) and chunk@3[0] = 2; step 6 sees three.
    ens = TemporalEnsembler(k=0.01)
    ens.add(0, np.full((7, 1), 1.0))
    ens.add(3, np.full((7, 1), 2.0))
    assert ens.action(3)[0] == pytest.approx((1 + 2 * 0.990049834) / 1.990049834)  # 1.497500...
    ens.add(6, np.full((7, 1), 4.0))
    w = [1.0, 0.990049834, 0.980198673]
    assert ens.action(6)[0] == pytest.approx((1 * w[0] + 2 * w[1] + 4 * w[2]) / sum(w))  # 2.313...
    assert ens.action(7)[0] == pytest.approx((2 * w[0] + 4 * w[1]) / (w[0] + w[1]))


def test_ensembler_refuses_uncovered_steps_and_disorder():
    ens = TemporalEnsembler(k=0.01)
    ens.add(3, np.zeros((2, 7)))
    with pytest.raises(LookupError):
        ens.action(2)
    with pytest.raises(ValueError):
        ens.add(3, np.zeros((2, 7)))
    with pytest.raises(LookupError):
        ens.action(5)


def test_gripper_is_binarized_and_the_arm_untouched():
    out = binarize_gripper(np.array([[0.1, -0.2, 0, 0, 0, 0, 0.3], [0.5, 0, 0, 0, 0, 0, -0.01],
                                     [0, 0, 0, 0, 0, 0, 0.0]]))
    np.testing.assert_array_equal(out[:, -1], [1.0, -1.0, -1.0])  # 0 -> open
    np.testing.assert_array_equal(out[:, :2], [[0.1, -0.2], [0.5, 0], [0, 0]])


# ---- results log, summary, resume ------------------------------------------------------------------------
TASKS = [SimpleNamespace(index=0, name="put_the_bowl", language="put the bowl"),
         SimpleNamespace(index=3, name="open_drawer", language="open the drawer")]


def _result(task, init, success, error=None, torch_threads=None):
    return EpisodeResult("libero_spatial", task, f"t{task}", init, success, 10, 1.5, error, torch_threads=torch_threads)


def test_plan_and_rank_split_cover_every_pair_once():
    plan = plan_episodes("libero_spatial", TASKS, first_init=2, count=3)
    assert [(e.task, e.init_index) for e in plan] == [(0, 2), (0, 3), (0, 4), (3, 2), (3, 3), (3, 4)]
    parts = [shard(plan, r, 4) for r in range(4)]
    assert sorted(e.key for p in parts for e in p) == sorted(e.key for e in plan)
    assert plan[0].stem == "libero_spatial_task00_init02"


def test_episodes_get_the_instruction_their_task_was_trained_with(capsys):
    from evaluation.runner import instructed_as_trained

    plan = plan_episodes("libero_spatial", TASKS, first_init=0, count=2)
    meta = {"cache": {"instructions": {"put_the_bowl": "put the akita bowl"}}}
    episodes = instructed_as_trained(plan, meta)
    assert [e.language for e in episodes] == ["put the akita bowl"] * 2 + ["open the drawer"] * 2
    assert [e.key for e in episodes] == [e.key for e in plan]
    said = capsys.readouterr().out
    assert "open_drawer" in said and "put_the_bowl" not in said
    assert [e.language for e in instructed_as_trained(plan, {})] == [e.language for e in plan]  # older checkpoints


def test_results_log_appends_reads_back_and_survives_a_cut_line(tmp_path):
    log = ResultsLog(tmp_path / "results.jsonl")
    log.append(_result(0, 0, True))
    log.append(_result(0, 1, False, error="worker process died (exit code 1)"))
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert json.loads(lines[1]) == {"suite": "libero_spatial", "task": 0, "task_name": "t0", "init_index": 1,
                                    "success": False, "steps": 10, "seconds": 1.5,
                                    "error": "worker process died (exit code 1)", "actions": None,
                                    "torch_threads": None}
    with open(tmp_path / "results.jsonl", "a") as f:
        f.write('{"suite": "libero_spatial", "task": 0, "tas')  # a crash mid-write
    log = ResultsLog(tmp_path / "results.jsonl")
    log.append(_result(0, 2, True))
    log.append(_result(0, 0, False))  # a repeated episode: the last line wins
    with pytest.warns(UserWarning, match="unreadable line"):
        results = {r.key: r for r in log.read()}
    assert set(results) == {("libero_spatial", 0, i) for i in range(3)}
    assert results[("libero_spatial", 0, 0)].success is False
    assert log.finished() == {("libero_spatial", 0, 0), ("libero_spatial", 0, 2)}  # the errored one runs again


def test_summary_counts_errors_as_failures_and_averages_tasks():
    plan = plan_episodes("libero_spatial", TASKS, first_init=0, count=4)
    results = [_result(0, 0, True), _result(0, 1, True), _result(0, 2, False, error="boom"), _result(0, 3, True),
               _result(3, 0, True), _result(3, 1, False), _result(7, 0, True)]  # task 7: not in the plan
    s = summarize(plan, results)
    assert (s["planned"], s["episodes"], s["successes"], s["errors"], s["complete"]) == (8, 6, 4, 1, False)
    t0, t3 = s["tasks"]
    assert (t0["success_rate"], t0["errors"], t3["success_rate"], t3["episodes"]) == (0.75, 1, 0.5, 2)
    assert s["mean_success_rate"] == pytest.approx((0.75 + 0.5) / 2)
    table = format_table(s)
    assert "75.0%" in table and "mean success 62.5%" in table and "--resume runs them again" in table


def test_out_dir_guard(tmp_path, capsys):
    log = ResultsLog(tmp_path / "results.jsonl")
    settings = {"weights_sha256": "ab12", "suite": "libero_spatial", "max_steps": 220, "ensemble_k": 0.01, "seed": 0,
                "env_seeds": "init index", "shard_index": 0, "shard_count": 1, "probe": None}
    assert _check_out_dir(tmp_path, log, settings, resume=False, threads=1) == {}  # empty: fine
    log.append(_result(0, 0, True, torch_threads=1))
    with pytest.raises(ConfigError, match="--resume"):
        _check_out_dir(tmp_path, log, settings, resume=False, threads=1)
    (tmp_path / "eval_config.json").write_text(json.dumps(settings))
    assert _check_out_dir(tmp_path, log, settings, resume=True, threads=1) == settings
    assert "warning" not in capsys.readouterr().out
    log.append(_result(0, 1, False, torch_threads=2))  # resumed once at 2 threads
    _check_out_dir(tmp_path, log, settings, resume=True, threads=1)
    warned = capsys.readouterr().out
    assert "holds episodes run at 1, 2 torch threads, this run has 1" in warned and "already mixes" in warned
    _check_out_dir(tmp_path, log, settings, resume=True, threads=3)
    assert "at 1, 2 torch threads, this run has 3" in capsys.readouterr().out
    only_two = ResultsLog(tmp_path / "two" / "results.jsonl")
    only_two.append(_result(0, 0, True, torch_threads=2))
    only_two.append(_result(0, 1, False, error="worker process died", torch_threads=3))  # rerun at this run's count
    _check_out_dir(tmp_path / "two", only_two, settings, resume=True, threads=1)
    warned = capsys.readouterr().out
    assert "at 2 torch threads, this run has 1" in warned and "OMP_NUM_THREADS=2 resumes as it was" in warned
    # a folder from before each episode carried its count: eval_config.json's count is its episodes'
    old_log = ResultsLog(tmp_path / "old" / "results.jsonl")
    old_log.append(_result(0, 0, True))
    (tmp_path / "old" / "eval_config.json").write_text(json.dumps({**settings, "torch_threads": 2}))
    assert _check_out_dir(tmp_path / "old", old_log, settings, resume=True, threads=1)["torch_threads"] == 2
    assert "holds episodes run at 2 torch threads, this run has 1" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="max_steps: recorded 220, now 6"):
        _check_out_dir(tmp_path, log, {**settings, "max_steps": 6}, resume=True, threads=1)
    older = {k: v for k, v in settings.items() if k != "env_seeds"}  # a folder of the rule "every reset seeded 0"
    (tmp_path / "eval_config.json").write_text(json.dumps(older))
    with pytest.raises(ConfigError, match="env_seeds: recorded None, now 'init index'"):
        _check_out_dir(tmp_path, log, settings, resume=True, threads=1)
    # a probe recorded before one of its fields existed is the same probe with that field at its default
    probe = asdict(InstructionProbe(zero_text=True, score_tasks=[1]))
    before_field = {k: v for k, v in probe.items() if k != "trained_words"}
    (tmp_path / "eval_config.json").write_text(json.dumps({**settings, "probe": before_field}))
    _check_out_dir(tmp_path, log, {**settings, "probe": probe}, resume=True, threads=1)
    with pytest.raises(ConfigError, match="probe.trained_words: recorded False, now True"):
        _check_out_dir(tmp_path, log, {**settings, "probe": {**probe, "zero_text": False, "trained_words": True}},
                       resume=True, threads=1)


# ---- agent: encode once, rolling history, batched replanning, ensembling ----------------------------------
class StandInPolicy:
    """Chunk value = 100 * call + position; gripper negative. Records what it was called with."""

    def __init__(self, horizon=7):
        self.config = SimpleNamespace(context_steps=3, horizon=horizon, action_dim=7)
        self.calls = []

    def predict_action_chunk(self, obs, num_steps=None, generator=None, noise=None):
        self.calls.append({k: v.clone() for k, v in obs.items()} | {"num_steps": num_steps, "noise": noise})
        b, h, call = obs["state_ee"].shape[0], self.config.horizon, len(self.calls) - 1
        chunk = torch.zeros(b, h, 7)
        chunk[:, :, 0] = 100 * call + torch.arange(h)
        chunk[:, :, 6] = -0.5
        return chunk


class StandInImageEncoder:
    def __init__(self):
        self.batches = []

    def encode(self, images):
        self.batches.append(len(images))
        return images.mean(dim=(1, 2, 3))[:, None, None].expand(-1, 197, 4).clone()


class StandInTextEncoder:
    def encode(self, texts):
        return torch.tensor([[float(len(t))] * 8 for t in texts])


def _obs(step, value=0):
    frame = np.full((128, 128, 3), value, np.uint8)
    return {"primary": frame, "wrist": frame, "ee": np.full(6, float(step)), "gripper": np.zeros(2)}


def test_agent_pads_history_batches_slots_and_ensembles():
    policy, encoder = StandInPolicy(), StandInImageEncoder()
    agent = Agent(policy, encoder, StandInTextEncoder(), torch.device("cpu"), ensemble_k=0.0)
    agent.start(0, "abc")
    agent.start(1, "abcdef")
    executed = []
    for step in range(4):
        agent.observe({0: _obs(step, value=step), 1: _obs(step, value=200)})
        executed.append(agent.act([0, 1]))
    assert encoder.batches == [4, 4, 4, 4]  # both cameras of both slots, one call per step
    assert len(policy.calls) == 2  # replanned at steps 0 and 3, both slots in one call
    first, second = policy.calls
    assert first["num_steps"] is None  # the sampler takes the checkpoint's own flow steps
    assert first["primary_tokens"].shape == (2, 3, 197, 4)
    assert first["state_ee"][0, :, 0].tolist() == [0, 0, 0]  # padded with the first frame
    assert second["state_ee"][0, :, 0].tolist() == [1, 2, 3]  # rolling window, current step last
    tokens = second["primary_tokens"][0, :, 0, 0]
    assert tokens[0] < tokens[1] < tokens[2]  # frames in step order
    assert second["text_embeds"][:, 0].tolist() == [3.0, 6.0]
    arm = [executed[t][0][0][0] for t in range(4)]
    assert arm == [0.0, 1.0, 2.0, pytest.approx((3 + 100) / 2)]  # k = 0: plain mean at step 3
    assert all(executed[t][s][0][6] == -1.0 for t in range(4) for s in (0, 1))
    assert executed[0][0][1].shape == (7, 7) and executed[1][0][1] is None


def test_agent_replans_each_slot_on_its_own_schedule():
    policy = StandInPolicy()
    agent = Agent(policy, StandInImageEncoder(), StandInTextEncoder(), torch.device("cpu"))
    agent.start(0, "a")
    agent.observe({0: _obs(0)})
    agent.act([0])
    agent.start(1, "b")  # starts one step later
    for step in (1, 2, 3):
        agent.observe({0: _obs(step), 1: _obs(step - 1)})
        agent.act([0, 1])
    assert [len(c["state_ee"]) for c in policy.calls] == [1, 1, 1]  # slot 0 @0, slot 1 @0, slot 0 @3


def test_each_episode_samples_its_own_noise_whatever_it_is_batched_with():
    def noise_of(starts, slot):
        policy = StandInPolicy()
        agent = Agent(policy, StandInImageEncoder(), StandInTextEncoder(), torch.device("cpu"))
        for s, seed in starts.items():
            agent.start(s, "go", seed=seed)
        agent.observe({s: _obs(0) for s in starts})
        agent.act(list(starts))
        [call] = policy.calls
        return call["noise"][list(starts).index(slot)]

    alone, batched = noise_of({0: 9}, 0), noise_of({3: 5, 1: 9}, 1)
    assert alone.shape == (7, 7) and torch.equal(alone, batched)
    assert not torch.equal(alone, noise_of({0: 10}, 0))
    episode = Episode("libero_spatial", 0, "t0", "go", 1)
    assert episode.seed(0) == 3708395467847572367  # fixed: a change here changes every recorded result
    seeds = {Episode("libero_spatial", t, "t", "go", i).seed(r) for t in (0, 1) for i in (0, 1) for r in (0, 1)}
    assert len(seeds) == 8


# ---- the episode loop over worker processes --------------------------------------------------------------
class FakeEnv:
    """Episode (task, init) ends with done after 2 + init steps. Task 7 cannot be built (a broken setup),
    task 8 raises in step 1, task 9 kills its worker process in step 1 (a segfaulting simulator)."""

    def __init__(self, suite, task):
        if task == 7:
            raise RuntimeError("EGL: no display")
        self.task = task

    def reset(self, init_index):
        self.init, self.steps = init_index, 0
        return _obs(0)

    def step(self, action):
        assert action.shape == (7,) and action[6] == -1.0
        self.steps += 1
        if self.task == 8 and self.steps == 1:
            raise FloatingPointError("simulation diverged")
        if self.task == 9 and self.steps == 1:
            os._exit(3)
        return _obs(self.steps), self.steps >= 2 + self.init

    def close(self):
        pass


def test_run_episodes_records_success_failure_errors_and_restarts_dead_workers():
    episodes = [Episode("libero_spatial", t, f"t{t}", "go", i) for t, i in [(0, 0), (9, 0), (0, 1), (8, 0), (0, 5),
                                                                            (0, 2)]]
    results, agent = [], Agent(StandInPolicy(), StandInImageEncoder(), StandInTextEncoder(), torch.device("cpu"))
    with EnvPool(2, FakeEnv, reply_timeout_s=120) as pool:
        run_episodes(episodes, agent, pool, max_steps=4, on_result=results.append)
        assert pool.restarts == 1
    got = {(r.task, r.init_index): (r.success, r.steps, r.error) for r in results}
    assert got[(0, 0)] == (True, 2, None)
    assert got[(0, 1)] == (True, 3, None)
    assert got[(0, 2)] == (True, 4, None)  # done at the last allowed step still counts
    assert got[(0, 5)] == (False, 4, None)  # ran out of steps
    assert got[(8, 0)] == (False, 0, "FloatingPointError: simulation diverged")
    assert got[(9, 0)][:2] == (False, 0) and "exit code 3" in got[(9, 0)][2]
    assert len(results) == len(episodes)


def test_a_streak_of_errors_aborts_the_run_without_recording_it():
    from evaluation.runner import BrokenSetup

    episodes = [Episode("libero_spatial", t, f"t{t}", "go", i) for t, i in [(8, 0), (0, 0), (8, 1), (7, 0), (7, 1),
                                                                            (7, 2), (0, 1)]]
    results, agent = [], Agent(StandInPolicy(), StandInImageEncoder(), StandInTextEncoder(), torch.device("cpu"))
    with EnvPool(1, FakeEnv, reply_timeout_s=120) as pool, pytest.raises(BrokenSetup, match="EGL: no display"):
        run_episodes(episodes, agent, pool, max_steps=4, on_result=results.append, max_error_streak=3)
    # the lone error before a clean episode is recorded; the streak (8, 1), (7, 0), (7, 1) is not
    assert [(r.task, r.init_index, r.error is None) for r in results] == [(8, 0, False), (0, 0, True)]


# ---- recordings ------------------------------------------------------------------------------------------
def test_recordings_of_an_episode_that_ends_in_an_error(tmp_path):
    from mcap.reader import make_reader

    from evaluation.recording import open_recorders

    episode = Episode("libero_goal", 2, "t2", "open the drawer", 7)
    recorders = open_recorders(tmp_path, episode, video=True, mcap=True)
    for step in range(3):
        for recorder in recorders:
            recorder.record(step, _obs(step, value=50 * step), np.zeros(7), np.zeros((7, 7)) if step == 0 else None)
    assert sorted(p.name for p in tmp_path.rglob("*.partial.*")) == ["libero_goal_task02_init07.partial.mcap",
                                                                     "libero_goal_task02_init07.partial.mp4"]
    for recorder in recorders:
        recorder.finish(3, None, "error")  # the worker died: no final observation
    assert not list(tmp_path.rglob("*.partial.*"))
    assert (tmp_path / "videos" / "libero_goal_task02_init07.mp4").stat().st_size > 0
    with open(tmp_path / "mcap" / "libero_goal_task02_init07.mcap", "rb") as f:
        reader = make_reader(f)
        [metadata] = list(reader.iter_metadata())
        topics = [channel.topic for _, channel, _ in reader.iter_messages()]
    assert metadata.metadata["instruction"] == "open the drawer" and metadata.metadata["init_index"] == "7"
    assert topics.count("/camera/primary") == 3 and topics.count("/predicted_chunk") == 1
    assert topics[-1] == "/outcome"


# ---- perturbation suites: their base suite's protocol, their own words ---------------------------------------
def test_perturbation_suite_keeps_its_own_words_and_a_base_suite_the_trained_ones():
    from evaluation.runner import instructed_as_trained
    from simulator.tasks import list_tasks

    meta = {"cache": {"instructions": {"put_the_bowl_on_the_stove": "put the bowl on the stove (trained words)"}}}
    base = instructed_as_trained(plan_episodes("libero_goal", list_tasks("libero_goal")[1:2], 0, 1), meta)
    lan = instructed_as_trained(plan_episodes("libero_goal_lan", list_tasks("libero_goal_lan")[1:2], 0, 1), meta)
    assert base[0].language == "put the bowl on the stove (trained words)"
    assert lan[0].task_name == base[0].task_name and lan[0].language == "place the bowl on the stove"


def test_perturbation_suite_summary_names_base_and_perturbation():
    from simulator.tasks import list_tasks

    plan = plan_episodes("libero_spatial_with_mug", list_tasks("libero_spatial_with_mug")[:1], 0, 2)
    summary = summarize(plan, [EpisodeResult.of(plan[0], True, 10, 1.0)])
    assert (summary["base_suite"], summary["perturbation"]) == ("libero_spatial", "with_mug")
    assert "libero_spatial_with_mug (perturbation with_mug of libero_spatial)" in format_table(summary)
    plain = summarize(plan_episodes("libero_spatial", list_tasks("libero_spatial")[:1], 0, 1), [])
    assert (plain["base_suite"], plain["perturbation"]) == ("libero_spatial", None)


def test_eval_settings_follow_the_suite(tmp_path, monkeypatch):
    """A perturbation suite inherits its base suite's max steps; one with 10 init states per task evaluates all
    10 by default and refuses a range past them in one line."""
    import evaluation.runner as runner

    monkeypatch.setattr(runner, "sha256_file", lambda path: "sha256:0")
    config = runner.EvalConfig(checkpoint=tmp_path, suite="libero_spatial_with_milk", out=tmp_path / "out")
    settings = runner._settings(config)
    assert settings["max_steps"] == 220 and settings["episodes_per_task"] == 10
    assert runner._settings(runner.EvalConfig(checkpoint=tmp_path, suite="libero_goal_lan", out=tmp_path,
                                              first_init=40))["episodes_per_task"] == 10
    with pytest.raises(ConfigError, match=r"init states 5\.\.14 outside 0\.\.9 \(libero_spatial_with_milk has 10"):
        runner._settings(runner.EvalConfig(checkpoint=tmp_path, suite="libero_spatial_with_milk", out=tmp_path,
                                           first_init=5, episodes_per_task=10))
    with pytest.raises(ConfigError, match="unknown suite"):
        runner._settings(runner.EvalConfig(checkpoint=tmp_path, suite="libero_goal_nonsense", out=tmp_path))
