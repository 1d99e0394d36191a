"""LIBERO task lookup: names, instructions, BDDL files and the fixed init states of each suite."""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from simulator.protocol import INIT_STATES_PER_TASK, SUITES


@dataclass(frozen=True)
class TaskInfo:
    index: int  # position in the suite (LIBERO task order 0, the identity order)
    name: str  # LIBERO task name, as in `<name>_demo.hdf5`
    language: str  # instruction the evaluator gives the policy (LIBERO's `task.language`)
    bddl_file: Path
    problem_name: str  # BDDL problem, e.g. "libero_tabletop_manipulation"


def _check_suite(suite: str) -> None:
    if suite not in SUITES:
        raise ConfigError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)}")


@lru_cache(maxsize=None)
def _benchmark(suite: str):
    from libero.libero import benchmark

    _check_suite(suite)
    with contextlib.redirect_stdout(io.StringIO()):  # it prints the task order it applies
        return benchmark.get_benchmark(suite)(task_order_index=0)


def list_tasks(suite: str) -> list[TaskInfo]:
    from libero.libero.envs.bddl_utils import get_problem_info

    bench = _benchmark(suite)
    tasks = []
    for i in range(bench.get_num_tasks()):
        task = bench.get_task(i)
        bddl_file = Path(bench.get_task_bddl_file_path(i))
        tasks.append(TaskInfo(index=i, name=task.name, language=task.language, bddl_file=bddl_file,
                              problem_name=get_problem_info(str(bddl_file))["problem_name"]))
    return tasks


def task_info(suite: str, task_index: int) -> TaskInfo:
    tasks = list_tasks(suite)
    if not 0 <= task_index < len(tasks):
        raise ConfigError(f"{suite} has tasks 0..{len(tasks) - 1}, not {task_index}")
    return tasks[task_index]


def init_states(suite: str, task_index: int) -> np.ndarray:
    """The task's fixed evaluation init states, (50, D) flattened MuJoCo states."""
    task_info(suite, task_index)  # validates the index
    states = np.asarray(_benchmark(suite).get_task_init_states(task_index), dtype=np.float64)
    if states.ndim != 2 or len(states) < INIT_STATES_PER_TASK:
        raise ConfigError(f"{suite} task {task_index}: expected ({INIT_STATES_PER_TASK}, D) init states, "
                         f"got {states.shape}")
    return states[:INIT_STATES_PER_TASK]
