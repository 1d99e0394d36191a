"""A `lerobot-eval` output folder read as an evaluation of this project's, so that `worlddit compare` sets LeRobot's
evaluator beside `worlddit eval`: per task, in all, and episode by episode (docs/LEROBOT.md).

LeRobot 0.6 writes `eval_info.json` with, per (suite, task id), the episodes' successes in rollout order. Episode k
of a task ran init state k: environment i of a batch of B starts at init state i and moves on by B at each reset,
and each batch's rollouts are listed environment by environment (lerobot.envs.libero, lerobot.scripts.lerobot_eval).
"""

from __future__ import annotations

from pathlib import Path

from common.errors import ConfigError
from common.files import read_json_object
from evaluation.results import EpisodeResult, plan_episodes, summarize

LEROBOT_INFO = "eval_info.json"


def is_lerobot_eval(path: Path) -> bool:
    path = Path(path)
    return (path / LEROBOT_INFO).is_file() if path.is_dir() else path.name == LEROBOT_INFO


def read_lerobot_eval(path: Path) -> tuple[dict, dict[tuple[int, int], bool]]:
    """(summary in `summarize`'s layout, {(task, init state): success}) of a lerobot-eval folder or its
    eval_info.json."""
    from simulator.tasks import list_tasks

    path = Path(path)
    file = path / LEROBOT_INFO if path.is_dir() else path
    info = read_json_object(file)
    try:
        runs = [(row["task_group"], int(row["task_id"]), [bool(s) for s in row["metrics"]["successes"]])
                for row in info["per_task"]]
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{file}: not a lerobot-eval eval_info.json with per-task successes ({e})") from None
    suites = sorted({suite for suite, _, _ in runs})
    if len(suites) != 1:
        raise ConfigError(f"{file}: holds {len(suites)} suites ({', '.join(suites) or 'none'}); compare one suite")
    (suite,) = suites
    tasks = {t.index: t for t in list_tasks(suite)}
    if unknown := sorted({task for _, task, _ in runs} - tasks.keys()):
        raise ConfigError(f"{file}: {suite} has no task {unknown[0]}")
    outcomes = {(task, k): success for _, task, successes in runs for k, success in enumerate(successes)}
    episodes = max((len(successes) for _, _, successes in runs), default=0)
    plan = [e for e in plan_episodes(suite, [tasks[t] for t in sorted({t for _, t, _ in runs})], 0, episodes)
            if (e.task, e.init_index) in outcomes]
    # LeRobot records neither an episode's steps nor its time; only the outcome is compared.
    results = [EpisodeResult.of(e, outcomes[e.task, e.init_index], steps=0, seconds=0.0) for e in plan]
    return summarize(plan, results), outcomes
