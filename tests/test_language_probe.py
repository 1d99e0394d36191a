"""The language probe of `worlddit eval` in the real simulator (libero_goal: ten tasks, one scene): another task's
goal is checked in the same episode, the swapped (or zeroed) instruction is what reaches the policy, and the
goals are counted per task."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from cli import app  # noqa: E402
from common.errors import ConfigError  # noqa: E402
from demos.expert import GraspPlan, PickPlaceExpert  # noqa: E402
from demos.record import pick_and_place_objects, place_position  # noqa: E402
from evaluation.agent import Agent  # noqa: E402
from evaluation.language_probe import GOALS_HELD, GoalScoredEnv, InstructionProbe  # noqa: E402
from simulator import LiberoEnv, task_info  # noqa: E402
from test_eval_sim import checkpoint  # noqa: E402,F401  (the tiny random checkpoint fixture)

pytestmark = pytest.mark.sim
SUITE, STOVE, PLATE, CABINET = "libero_goal", 1, 8, 4


def expert_actions(task: int, init_index: int) -> list[np.ndarray]:
    """The scripted expert's actions from an init state until its task succeeds (physics only)."""
    actions = []
    with LiberoEnv(SUITE, task, render=False) as env:
        obs, done = env.reset(init_index), False
        expert = PickPlaceExpert(*pick_and_place_objects(env), GraspPlan())
        while not done and len(actions) < env.max_steps:
            actions.append(expert.act(obs, place_position(env, expert.place_target)))
            obs, _, done, _ = env.step(actions[-1])
    assert done, "the expert puts the bowl on the plate from init state 0"
    return actions


def test_another_tasks_goal_is_checked_in_the_same_episode():
    """The bowl put on the plate (task 8's goal) with task 1's goal as the episode's: task 8's goal is seen to hold,
    from the expert's last step on, and the episode does not end; task 4's goal never holds."""
    actions = expert_actions(PLATE, 0)
    env = GoalScoredEnv(SUITE, PLATE, success_task=STOVE, score_tasks=(CABINET,))
    try:
        assert env.reset(0)[GOALS_HELD] == []
        steps = [env.step(a) for a in actions]
    finally:
        env.close()
    assert not any(done for _, done in steps)
    held = [obs[GOALS_HELD] for obs, _ in steps]
    assert held[-1] == [PLATE] and held.count([]) == len(held) - 1, held


@pytest.fixture
def instructions_seen(monkeypatch):
    """Every (instruction, text embeddings) an Agent starts an episode with."""
    seen = []
    start = Agent.start

    def spy(self, slot, instruction, seed=None):
        start(self, slot, instruction, seed)
        seen.append((instruction, self._episodes[slot].text_embeds.clone()))

    monkeypatch.setattr(Agent, "start", spy)
    return seen


def run_probe(ckpt, out, *options):
    result = CliRunner().invoke(app, ["eval", str(ckpt), "--suite", SUITE, "--out", str(out), "--tasks",
                                      f"{PLATE},{CABINET}", "--episodes-per-task", "1", "--max-steps", "3",
                                      "--device", "cpu", *options])
    assert result.exit_code == 0, result.output
    return result.output


def test_the_swapped_instruction_reaches_the_policy_and_every_goal_is_scored(checkpoint, tmp_path,  # noqa: F811
                                                                            instructions_seen):
    output = run_probe(checkpoint, tmp_path / "swap", "--instruct-as", STOVE, "--score-tasks", f"{PLATE},{CABINET}")
    stove_words = task_info(SUITE, STOVE).language  # the tiny checkpoint records no training instructions
    assert [words for words, _ in instructions_seen] == [stove_words, stove_words]
    lines = [json.loads(line) for line in (tmp_path / "swap" / "goals.jsonl").read_text().splitlines()]
    assert sorted((line["task"], line["instruction"], line["goals_held"]) for line in lines) == [
        (CABINET, stove_words, []), (PLATE, stove_words, [])]  # three random steps reach no goal
    summary = json.loads((tmp_path / "swap" / "language_summary.json").read_text())
    assert summary["probe"] == f"instructed as task {STOVE}"
    assert [(row["task"], sorted(row["rates"]), row["episodes"]) for row in summary["tasks"]] == [
        (CABINET, ["1", "4", "8"], 1), (PLATE, ["1", "4", "8"], 1)]
    assert all(r["successes"] == 0 and r["wilson95"] is not None for row in summary["tasks"]
               for r in row["rates"].values())
    assert "language probe" in output and f"success is task {STOVE}'s goal in every row" in output
    assert json.loads((tmp_path / "swap" / "summary.json").read_text())["success_is_goal_of"] == STOVE
    settings = json.loads((tmp_path / "swap" / "eval_config.json").read_text())
    assert settings["probe"]["instruct_as"] == STOVE


def test_zeroed_and_unrelated_instructions_reach_the_policy(checkpoint, tmp_path, instructions_seen):  # noqa: F811
    run_probe(checkpoint, tmp_path / "zero", "--zero-text")
    assert "success_is_goal_of" not in json.loads((tmp_path / "zero" / "summary.json").read_text())  # its own goal
    assert len(instructions_seen) == 2 and all(not embeds.any() for _, embeds in instructions_seen)
    instructions_seen.clear()
    run_probe(checkpoint, tmp_path / "other", "--instruction", "stack the blocks")
    assert [words for words, _ in instructions_seen] == ["stack the blocks"] * 2
    assert all(embeds.any() for _, embeds in instructions_seen)


def test_probe_options_are_checked():
    with pytest.raises(ConfigError, match="alternatives"):
        InstructionProbe(instruct_as=1, zero_text=True)
    with pytest.raises(ConfigError, match="empty"):
        InstructionProbe(instruction=" ")
    with pytest.raises(ConfigError, match="alternatives"):
        InstructionProbe(zero_text=True, trained_words=True)
    assert InstructionProbe.of(None, None, False, False, None) is None
    with pytest.raises(ConfigError, match="outside"):
        InstructionProbe(instruct_as=10).instruct([_episode()], {})


def _episode(suite=SUITE):
    from evaluation.results import plan_episodes

    return plan_episodes(suite, [task_info(suite, PLATE)], 0, 1)[0]


def test_trained_words_replace_a_paraphrase():
    """`--trained-words` on libero_goal_lan: the plate's episode gets its training words, not the paraphrase; a
    checkpoint without them for that task is refused rather than left with the paraphrase."""
    episode = _episode("libero_goal_lan")
    assert episode.language == "place the bowl on top of the plate"
    meta = {"cache": {"instructions": {episode.task_name: "put the bowl on the plate"}}}
    probe = InstructionProbe(trained_words=True)
    assert [e.language for e in probe.instruct([episode], meta)] == ["put the bowl on the plate"]
    assert probe.describe() == "own tasks' training words"
    with pytest.raises(ConfigError, match="no training instruction for put_the_bowl_on_the_plate"):
        probe.instruct([episode], {"cache": {"instructions": {"put_the_bowl_on_the_stove": "put the bowl"}}})


def test_trained_words_from_a_checkpoint_without_them_are_refused_in_one_line(checkpoint, tmp_path):  # noqa: F811
    result = CliRunner().invoke(app, ["eval", str(checkpoint), "--suite", "libero_goal_lan", "--out", str(tmp_path),
                                      "--tasks", str(PLATE), "--episodes-per-task", "1", "--trained-words",
                                      "--device", "cpu"])
    last = result.output.strip().splitlines()[-1]
    assert result.exit_code != 0 and "Traceback" not in result.output, result.output
    assert last.startswith("worlddit: error: --trained-words: the checkpoint records no training instruction"), last
    assert not (tmp_path / "eval_config.json").exists()  # refused before the simulator is checked and run


def test_a_goal_of_another_scene_is_refused():
    from evaluation.language_probe import goal_states

    with LiberoEnv("libero_spatial", 0, render=False) as env, pytest.raises(ConfigError, match="does not have"):
        goal_states(SUITE, 2, env.raw.object_states_dict, env.task.name)  # the wine bottle on the cabinet
