"""The episode plan, the append-only results log (`results.jsonl`), and the per-task summary."""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional

from evaluation.stats import wilson_interval

RESULTS, SUMMARY, SETTINGS = "results.jsonl", "summary.json", "eval_config.json"  # the files of an eval folder
SUCCESS_GOAL = "success_is_goal_of"  # summary.json: the task whose goal `success` counts, when not each row's own


def success_goal_marks(instruct_as: Optional[int]) -> dict:
    """What summary.json says of whose goal `success` counts: under `eval --instruct-as B`, B's in every task's
    row, which no plain run's counts compare with; nothing where each row counts its own task's goal."""
    return {} if instruct_as is None else {SUCCESS_GOAL: instruct_as}


@dataclass(frozen=True)
class Episode:
    suite: str
    task: int
    task_name: str
    language: str
    init_index: int

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.suite, self.task, self.init_index)

    @property
    def stem(self) -> str:
        """File name stem of this episode's video / MCAP."""
        return f"{self.suite}_task{self.task:02d}_init{self.init_index:02d}"

    def seed(self, run_seed: int) -> int:
        """The seed of this episode's sampler noise: a function of the run's seed and the episode alone, so the
        environment, batch, rank or shard it runs in does not change it."""
        digest = hashlib.sha256(f"{run_seed}/{self.suite}/{self.task}/{self.init_index}".encode()).digest()
        return int.from_bytes(digest[:8], "little") >> 1  # torch seeds are below 2**64


@dataclass(frozen=True)
class EpisodeResult:
    suite: str
    task: int
    task_name: str
    init_index: int
    success: bool
    steps: int  # policy steps executed (settle steps not counted)
    seconds: float  # wall clock, reset included
    error: Optional[str] = None  # worker crash or simulator fault: a failure until --resume reruns it
    actions: Optional[str] = None  # sha256 (16 hex digits) of the executed actions as float32: same hash, same run
    # torch's intra-op threads the policy ran at: on the CPU they move its last bits, and closed loop those bits can
    # flip an outcome, so episodes compare one by one only at the same count (docs/DESIGN.md)
    torch_threads: Optional[int] = None

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.suite, self.task, self.init_index)

    @classmethod
    def of(cls, episode: Episode, success: bool, steps: int, seconds: float, error: Optional[str] = None,
           actions: Optional[str] = None, torch_threads: Optional[int] = None):
        return cls(episode.suite, episode.task, episode.task_name, episode.init_index, bool(success and error is None),
                   int(steps), round(float(seconds), 3), error, actions, torch_threads)


def plan_episodes(suite: str, tasks, first_init: int, count: int) -> list[Episode]:
    """(task, init state) pairs in task-major order; `tasks` are `simulator.tasks.TaskInfo`s."""
    inits = range(first_init, first_init + count)
    return [Episode(suite, t.index, t.name, t.language, i) for t in tasks for i in inits]


def shard(episodes: list[Episode], rank: int, world_size: int) -> list[Episode]:
    """This rank's share of the plan; split before resume filtering so the split never depends on timing."""
    return episodes[rank::world_size]


class ResultsLog:
    """`results.jsonl`: one JSON line per finished episode, written by one `os.write` on an O_APPEND file
    descriptor, so the line is on disk the moment the episode ends and several ranks can share the file."""

    def __init__(self, path: Path):
        self.path = Path(path)
        if self.path.exists() and self.path.stat().st_size and not _ends_with_newline(self.path):
            with open(self.path, "ab") as f:  # a previous run died mid-line: later lines start fresh
                f.write(b"\n")

    def read(self, folder_threads: Optional[int] = None) -> list[EpisodeResult]:
        """All results, the last line winning for a repeated episode; a line cut short by a crash is skipped.
        `folder_threads`: the one torch thread count a folder from before each line recorded its own gives to the
        lines without one (its eval_config.json's)."""
        if not self.path.exists():
            return []
        results = {}
        for n, line in enumerate(self.path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                result = EpisodeResult(**json.loads(line))
            except (json.JSONDecodeError, TypeError) as e:
                warnings.warn(f"{self.path}:{n}: unreadable line skipped ({e})")
                continue
            if result.torch_threads is None and folder_threads is not None:
                result = replace(result, torch_threads=folder_threads)
            results[result.key] = result
        return list(results.values())

    def finished(self) -> set[tuple[str, int, int]]:
        """Episodes a resumed run skips: not those that ended in an error (a dead worker, an EGL fault), which
        says nothing of the policy; they run again and their new line wins."""
        return {r.key for r in self.read() if r.error is None}

    def append(self, result: EpisodeResult) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            os.write(fd, (json.dumps(asdict(result)) + "\n").encode())
        finally:
            os.close(fd)


def _ends_with_newline(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


def summarize(plan: list[Episode], results: list[EpisodeResult]) -> dict:
    """Success per task and the suite mean (mean of the per-task rates) over the planned episodes, each rate with
    its Wilson 95% interval ("wilson95"); the suite's interval is that of all its episodes pooled, the rate the
    mean equals when every task has the same number of episodes, as the protocol's have."""
    planned = {e.key: e for e in plan}
    done = [r for r in results if r.key in planned]
    per_task = {}
    for e in plan:
        per_task.setdefault(e.task, {"task": e.task, "task_name": e.task_name, "planned": 0, "episodes": 0,
                                     "successes": 0, "errors": 0})["planned"] += 1
    for r in done:
        row = per_task[r.task]
        row["episodes"] += 1
        row["successes"] += r.success
        row["errors"] += r.error is not None
    for row in per_task.values():
        row["success_rate"] = row["successes"] / row["episodes"] if row["episodes"] else None
        row["wilson95"] = wilson_interval(row["successes"], row["episodes"])
    rates = [row["success_rate"] for row in per_task.values() if row["success_rate"] is not None]
    successes = sum(r.success for r in done)
    suite = plan[0].suite if plan else None
    return {
        "suite": suite,
        **_suite_names(suite),
        "planned": len(plan),
        "episodes": len(done),
        "complete": len(done) == len(plan),
        "successes": successes,
        "errors": sum(r.error is not None for r in done),
        "mean_success_rate": sum(rates) / len(rates) if rates else None,
        "wilson95": wilson_interval(successes, len(done)),
        "tasks": sorted(per_task.values(), key=lambda row: row["task"]),
    }


def format_rate(rate: Optional[float], interval: Optional[tuple[float, float]]) -> str:
    """'70.0% [39.7, 89.2]': a rate in percent with its 95% interval."""
    if rate is None:
        return "-"
    return f"{100 * rate:5.1f}% [{100 * interval[0]:4.1f}, {100 * interval[1]:5.1f}]"


def _suite_names(suite: Optional[str]) -> dict:
    """The base suite and the perturbation (None for the five suites) a summary names."""
    from simulator.tasks import eval_suites

    info = eval_suites().get(suite) if suite else None
    return {"base_suite": info.base if info else suite, "perturbation": info.perturbation if info else None}


def format_table(summary: dict) -> str:
    lines = [f"{'task':>4}  {'success [95% interval]':<22}  {'done':>9}  {'errors':>6}  name", "-" * 88]
    for row in summary["tasks"]:
        lines.append(f"{row['task']:>4}  {format_rate(row['success_rate'], row['wilson95']):<22}  "
                     f"{row['episodes']:>4}/{row['planned']:<4}  {row['errors']:>6}  {row['task_name']}")
    pooled = "" if summary["wilson95"] is None else \
        f" (95% interval {100 * summary['wilson95'][0]:.1f}..{100 * summary['wilson95'][1]:.1f}%)"
    mean = "-" if summary["mean_success_rate"] is None else f"{100 * summary['mean_success_rate']:.1f}%"
    name = summary["suite"]
    if summary.get("perturbation"):
        name += f" (perturbation {summary['perturbation']} of {summary['base_suite']})"
    lines += ["-" * 88, f"{name}: mean success {mean}{pooled} over {len(summary['tasks'])} tasks, "
                        f"{summary['episodes']}/{summary['planned']} episodes, {summary['errors']} errors"]
    if summary["errors"]:
        lines.append(f"{summary['errors']} episodes ended in an error and count as failures; --resume runs them again")
    if summary.get(SUCCESS_GOAL) is not None:
        lines.append(f"success is task {summary[SUCCESS_GOAL]}'s goal in every row (eval --instruct-as)")
    return "\n".join(lines)
