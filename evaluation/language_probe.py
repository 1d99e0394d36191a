"""What the instruction does: `worlddit eval` with another task's instruction, an unrelated one, or none (text
tokens zeroed), each episode scored by several tasks' LIBERO success predicates (docs/DESIGN.md, "Evaluation
protocol").

In a suite whose tasks share one scene (libero_goal), task A's init states can be run with task B's instruction
and both goals checked in the same episode: a policy that follows its words reaches B, one that ignores them
reaches A. On a perturbation suite (`_lan`: paraphrased words, and init states of its own), each task's training
words (`--trained-words`) separate what the words cost from what the new layouts do. The episode ends when the
goal it was instructed towards holds (B's, or its own task's when the instruction is unrelated, zeroed or its own),
so results.jsonl's `success` is that goal's; every scored goal that held at any step is written to `goals.jsonl`
(one line per episode, the last line of a rerun episode winning) and counted in `language_summary.json`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, fields, replace
from functools import partial
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from common.errors import ConfigError
from common.files import atomic_write_json
from evaluation.results import Episode, success_goal_marks
from evaluation.stats import wilson_interval
from evaluation.workers import Observation, SimulatorEnv
from model.io import training_instructions

GOALS = "goals.jsonl"
LANGUAGE_SUMMARY = "language_summary.json"
GOALS_HELD = "goals_held"  # the observation key a goal-scoring environment adds: task indices whose goal holds


@dataclass
class InstructionProbe:
    """`worlddit eval --instruct-as B | --instruction TEXT | --zero-text | --trained-words [--score-tasks ...]`."""

    instruct_as: Optional[int] = None  # every episode gets this task's instruction (as trained) and ends at its goal
    instruction: Optional[str] = None  # every episode gets this text (an unrelated instruction)
    zero_text: bool = False  # the text tokens the policy sees are zeros
    trained_words: bool = False  # every episode gets its own task's training words, a perturbation suite's too
    score_tasks: list[int] = field(default_factory=list)  # further tasks whose goals are checked in every episode

    def __post_init__(self) -> None:
        self.score_tasks = sorted(set(self.score_tasks))
        chosen = [self.instruct_as is not None, self.instruction is not None, self.zero_text, self.trained_words]
        if sum(chosen) > 1:
            raise ConfigError("--instruct-as, --instruction, --zero-text and --trained-words are alternatives: "
                              "give one")
        if self.instruction is not None and not self.instruction.strip():
            raise ConfigError("--instruction is empty; --zero-text gives the policy no words")

    @classmethod
    def of(cls, instruct_as: Optional[int], instruction: Optional[str], zero_text: bool, trained_words: bool,
           score_tasks: Optional[list[int]]) -> Optional["InstructionProbe"]:
        """The probe the options ask for, or None when they ask for none (a plain evaluation)."""
        if instruct_as is None and instruction is None and not zero_text and not trained_words and not score_tasks:
            return None
        return cls(instruct_as, instruction, zero_text, trained_words, list(score_tasks or []))

    @classmethod
    def from_record(cls, record: Optional[dict]) -> Optional["InstructionProbe"]:
        """The probe an eval_config.json records (None: a plain evaluation); a field it lacks takes its default,
        one this version does not know is refused."""
        if record is None:
            return None
        if not isinstance(record, dict):
            raise ConfigError(f"eval_config.json: its probe is {record!r}, not a probe's settings")
        unknown = sorted(record.keys() - {f.name for f in fields(cls)})
        if unknown:
            raise ConfigError(f"eval_config.json: probe settings {unknown} are unknown to this worlddit (written by "
                              f"another version?)")
        return cls(**record)

    def goal_tasks(self, task: int) -> list[int]:
        """The tasks whose goals an episode of `task` is scored by: its own, the instructed one, the others asked."""
        return sorted({task, *([] if self.instruct_as is None else [self.instruct_as]), *self.score_tasks})

    def instruct(self, episodes: list[Episode], meta: dict) -> list[Episode]:
        """The episodes with the probe's instruction; `meta` is the checkpoint's (its training instructions)."""
        if not episodes:
            return episodes
        from simulator import list_tasks

        suite = episodes[0].suite
        tasks = list_tasks(suite)
        bad = [t for t in [self.instruct_as, *self.score_tasks] if t is not None and not 0 <= t < len(tasks)]
        if bad:
            raise ConfigError(f"--instruct-as/--score-tasks {bad} outside {suite}'s tasks 0..{len(tasks) - 1}")
        if self.instruction is not None:
            return [replace(e, language=self.instruction) for e in episodes]
        if self.trained_words:
            trained = training_instructions(meta)
            untrained = sorted({e.task_name for e in episodes} - trained.keys())
            if untrained:
                raise ConfigError(f"--trained-words: the checkpoint records no training instruction for "
                                  f"{', '.join(untrained)}")
            return [replace(e, language=trained[e.task_name]) for e in episodes]
        if self.instruct_as is None:
            return episodes
        task = tasks[self.instruct_as]
        words = training_instructions(meta).get(task.name, task.language)
        return [replace(e, language=words) for e in episodes]

    def summary_marks(self) -> dict:
        """What summary.json must say of this probe (evaluation.results.success_goal_marks)."""
        return success_goal_marks(self.instruct_as)

    def text_encoder(self, encoder):
        return ZeroText(encoder) if self.zero_text else encoder

    def env_factory(self):
        """(suite, task) -> the environment that scores this probe's goals (picklable, for the workers)."""
        return partial(GoalScoredEnv, success_task=self.instruct_as, score_tasks=tuple(self.score_tasks))

    def recorder(self, out: Path, episode: Episode) -> "GoalLog":
        return GoalLog(Path(out) / GOALS, episode)

    def summarize(self, out: Path, plan: list[Episode]) -> dict:
        """Per evaluated task: for every goal checked, the episodes in which it held, with Wilson 95% intervals;
        written to `language_summary.json`."""
        summary = {"probe": self.describe(),
                   "tasks": summarize_goals(plan, read_goals(Path(out) / GOALS), self.goal_tasks)}
        atomic_write_json(Path(out) / LANGUAGE_SUMMARY, summary, indent=1)
        print(format_goals(summary))
        return summary

    def describe(self) -> str:
        if self.instruct_as is not None:
            return f"instructed as task {self.instruct_as}"
        if self.instruction is not None:
            return f"instructed {self.instruction!r}"
        if self.trained_words:
            return "own tasks' training words"
        return "text tokens zeroed" if self.zero_text else "own instructions"


class ZeroText:
    """A text encoder whose embeddings are zeros of the wrapped encoder's shape and dtype."""

    def __init__(self, encoder):
        self.encoder = encoder

    def encode(self, texts: list[str]) -> torch.Tensor:
        return torch.zeros_like(self.encoder.encode(texts))


class GoalScoredEnv(SimulatorEnv):
    """A task's environment that also checks other tasks' BDDL goals (the same scene's objects) at every step:
    the observation lists the tasks whose goal holds (GOALS_HELD); an episode ends when `success_task`'s goal
    holds (None: the environment's own task, LIBERO's success)."""

    def __init__(self, suite: str, task_index: int, success_task: Optional[int] = None,
                 score_tasks: tuple[int, ...] = ()):
        super().__init__(suite, task_index)
        self.success_task = task_index if success_task is None else success_task
        scored = {task_index, self.success_task, *score_tasks}
        self._goals = {t: goal_states(suite, t, self._env.raw.object_states_dict, self._env.task.name) for t in scored}

    def reset(self, init_index: int) -> Observation:
        return {**super().reset(init_index), GOALS_HELD: self._held()}

    def step(self, action: np.ndarray) -> tuple[Observation, bool]:
        obs, _ = super().step(action)
        held = self._held()
        return {**obs, GOALS_HELD: held}, self.success_task in held

    def _held(self) -> list[int]:
        raw = self._env.raw
        return [t for t, goal in self._goals.items() if all(raw._eval_predicate(state) for state in goal)]


def goal_states(suite: str, task_index: int, scene_objects: dict, scene: str) -> list:
    """Task `task_index`'s BDDL goal (LIBERO's parsed predicates), checked to name only objects of `scene`."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    from simulator import task_info

    task = task_info(suite, task_index)
    goal = robosuite_parse_problem(str(task.bddl_file))["goal_state"]
    missing = sorted({name for state in goal for name in state[1:] if name not in scene_objects})
    if missing:
        raise ConfigError(f"{task.name}'s goal names {missing}, which the scene of {scene} does not have: only "
                          f"tasks of one scene can be scored together")
    return goal


class GoalLog:
    """Recorder: the goals that held at any step of one episode, one line appended to goals.jsonl at its end."""

    def __init__(self, path: Path, episode: Episode):
        self.path, self.episode, self.held = path, episode, set()

    def record(self, step: int, obs: Observation, action, chunk) -> None:
        self.held.update(obs.get(GOALS_HELD, ()))

    def finish(self, step: int, obs: Optional[Observation], outcome: str) -> None:
        if obs is not None:
            self.held.update(obs.get(GOALS_HELD, ()))
        e = self.episode
        line = {"task": e.task, "init_index": e.init_index, "instruction": e.language, "steps": step,
                "goals_held": sorted(self.held), "error": outcome == "error"}
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            os.write(fd, (json.dumps(line) + "\n").encode())  # one write: whole lines from any process
        finally:
            os.close(fd)


def read_goals(path: Path) -> dict[tuple[int, int], dict]:
    """goals.jsonl by (task, init_index), the last line winning; a line cut short by a crash is skipped."""
    lines = {}
    if path.is_file():
        for text in path.read_text().splitlines():
            try:
                line = json.loads(text)
            except json.JSONDecodeError:
                continue
            lines[(line["task"], line["init_index"])] = line
    return lines


def summarize_goals(plan: list[Episode], goals: dict[tuple[int, int], dict], goal_tasks) -> list[dict]:
    """Per planned task: episodes logged (errors count as failures) and, for each goal `goal_tasks(task)` names,
    the episodes it held in."""
    rows = {}
    for e in plan:
        row = rows.setdefault(e.task, {"task": e.task, "task_name": e.task_name, "planned": 0, "episodes": 0,
                                       "instruction": None, "held": {str(t): 0 for t in goal_tasks(e.task)}})
        row["planned"] += 1
        line = goals.get((e.task, e.init_index))
        if line is None:
            continue
        row["episodes"] += 1
        row["instruction"] = line["instruction"]
        for t in line["goals_held"] if not line["error"] else ():
            row["held"][str(t)] += 1
    for row in rows.values():
        row["rates"] = {t: {"successes": k, "rate": k / row["episodes"] if row["episodes"] else None,
                            "wilson95": wilson_interval(k, row["episodes"])} for t, k in row.pop("held").items()}
    return [rows[t] for t in sorted(rows)]


def format_goals(summary: dict) -> str:
    lines = [f"language probe ({summary['probe']}): episodes in which each task's goal held"]
    for row in summary["tasks"]:
        held = ", ".join(f"goal {t}: {r['successes']}/{row['episodes']}" for t, r in row["rates"].items()) or "none"
        lines.append(f"  task {row['task']} ({row['episodes']}/{row['planned']} episodes, instructed "
                     f"{row['instruction']!r}): {held}")
    return "\n".join(lines)
