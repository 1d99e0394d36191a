"""LIBERO task lookup: names, instructions, BDDL files and the fixed init states of each suite.

Besides the five suites, the simulator package installs LIBERO-PRO's perturbations of them (`<base>_lan`:
paraphrased instructions, `_swap`: swapped positions, `_object`: changed objects, `_task`: changed tasks,
`_with_<thing>`: a distractor, ...). A perturbation suite is evaluated under its base suite's protocol
constants, its task i is the base suite's task i, and its instruction is its own BDDL's `(:language ...)`:
LIBERO's `task.language` is made from the file name, which a paraphrase keeps. Only suites the benchmark
registers and whose BDDL and init-state files are all installed are offered.

Listing tasks reads the benchmark's tables and BDDL headers only, so it never imports robosuite (which warns
on import): a LeRobot source looks its task names up here without starting the simulator.
"""

from __future__ import annotations

import contextlib
import io
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from simulator.protocol import INIT_STATES_PER_TASK, MAX_POLICY_STEPS, SUITES


@dataclass(frozen=True)
class TaskInfo:
    index: int  # position in the suite (LIBERO task order 0, the identity order)
    name: str  # LIBERO task name, as in `<name>_demo.hdf5`
    language: str  # instruction the evaluator gives the policy (module docstring: which words)
    bddl_file: Path
    problem_name: str  # BDDL problem, e.g. "libero_tabletop_manipulation"


@dataclass(frozen=True)
class SuiteInfo:
    name: str
    base: str  # the one of SUITES whose protocol constants it uses (itself for those five)
    perturbation: str | None  # the name's rest after the base, e.g. "lan", "with_mug"; None for the five

    @property
    def max_steps(self) -> int:
        return MAX_POLICY_STEPS[self.base]


def _base_of(suite: str) -> str | None:
    bases = [b for b in SUITES if suite == b or suite.startswith(b + "_")]
    return max(bases, key=len) if bases else None


@lru_cache(maxsize=None)
def eval_suites() -> dict[str, SuiteInfo]:
    """Every suite `worlddit eval` can run: the five, then the installed perturbation suites, by name."""
    from libero.libero import get_libero_path
    from libero.libero.benchmark import task_maps

    bddl_root, init_root = Path(get_libero_path("bddl_files")), Path(get_libero_path("init_states"))
    found = {s: SuiteInfo(s, s, None) for s in SUITES}
    for name in sorted(task_maps):
        base = _base_of(name)
        tasks = list(task_maps[name].values())
        if name in found or base is None or not tasks:
            continue
        if all((bddl_root / t.problem_folder / t.bddl_file).is_file()
               and _init_file(init_root / t.problem_folder / t.init_states_file) is not None for t in tasks):
            found[name] = SuiteInfo(name, base, name[len(base) + 1:])
    return found


def suite_info(suite: str) -> SuiteInfo:
    suites = eval_suites()
    if suite not in suites:
        raise ConfigError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)} or an installed "
                          f"perturbation suite (`worlddit check-sim --list-suites`)")
    return suites[suite]


def _init_file(stem: Path) -> Path | None:
    """The init-state file LIBERO loads for `stem` (the simulator package ships them as `.npz`)."""
    for path in (stem, stem.with_name(stem.name + ".npz")):
        if path.is_file():
            return path
    return None


@lru_cache(maxsize=None)
def _benchmark(suite: str):
    from libero.libero import benchmark

    suite_info(suite)
    with contextlib.redirect_stdout(io.StringIO()):  # it prints the task order it applies
        return benchmark.get_benchmark_dict()[suite](task_order_index=0)


_BDDL_FIELD = {"problem": re.compile(r"\(\s*problem\s+([^\s()]+)\s*\)", re.I),
               "language": re.compile(r"\(\s*:language\s+([^()]*)\)", re.I)}


def read_bddl_header(bddl_file: Path) -> dict[str, str]:
    """The BDDL problem name and `(:language ...)` words, lower case as LIBERO's own parser gives them (its
    environments instruct with those)."""
    text = Path(bddl_file).read_text(encoding="utf-8")
    found = {k: pattern.search(text) for k, pattern in _BDDL_FIELD.items()}
    return {"problem": found["problem"].group(1).lower() if found["problem"] else "unknown",
            "language": " ".join(found["language"].group(1).lower().split()) if found["language"] else ""}


@lru_cache(maxsize=None)
def _tasks(suite: str) -> tuple[TaskInfo, ...]:
    bench, perturbed = _benchmark(suite), suite_info(suite).perturbation is not None
    tasks = []
    for i in range(bench.get_num_tasks()):
        task = bench.get_task(i)
        bddl_file = Path(bench.get_task_bddl_file_path(i))
        header = read_bddl_header(bddl_file)
        tasks.append(TaskInfo(index=i, name=task.name, language=header["language"] if perturbed else task.language,
                              bddl_file=bddl_file, problem_name=header["problem"]))
    return tuple(tasks)


def list_tasks(suite: str) -> list[TaskInfo]:
    return list(_tasks(suite))


def task_info(suite: str, task_index: int) -> TaskInfo:
    tasks = _tasks(suite)
    if not 0 <= task_index < len(tasks):
        raise ConfigError(f"{suite} has tasks 0..{len(tasks) - 1}, not {task_index}")
    return tasks[task_index]


def init_states(suite: str, task_index: int) -> np.ndarray:
    """The task's fixed evaluation init states, (N, D) flattened MuJoCo states: N = 50 in the five suites
    (the first 50 where a file has more), fewer in some perturbation suites."""
    task_info(suite, task_index)  # validates the index
    states = np.asarray(_benchmark(suite).get_task_init_states(task_index), dtype=np.float64)
    needed = INIT_STATES_PER_TASK if suite in SUITES else 1
    if states.ndim != 2 or len(states) < needed:
        raise ConfigError(f"{suite} task {task_index}: expected ({needed}+, D) init states, got {states.shape}")
    return states[:INIT_STATES_PER_TASK]


def init_state_count(suite: str) -> int:
    """Init states per task of `suite` (its tasks all ship the same number)."""
    return len(init_states(suite, 0))
