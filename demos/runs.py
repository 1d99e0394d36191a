"""What `demo-data` and `demo-frames` share: the store of finished init states that lets an interrupted run
resume (one file per init state under OUT/.episodes/, removed when the run finishes), the check that a finished
run with the same settings is reused, and the split of a run's init states over worker processes."""

from __future__ import annotations

import json
import multiprocessing as mp
from dataclasses import asdict
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.files import atomic_write
from simulator.protocol import ENV_SEEDS, INIT_STATES_PER_TASK

EPISODES_DIR = ".episodes"  # finished episodes of a run in progress; rerunning the command resumes from them


def episode_file(out: Path, task_index: int, init_index: int) -> Path:
    """Where a run in progress keeps one finished init state; rerunning the command resumes from these."""
    return Path(out) / EPISODES_DIR / f"task{task_index:03d}_init{init_index:02d}.npz"


def save_episode_file(path: Path, meta: dict, arrays: dict[str, np.ndarray]) -> None:
    """One finished init state (JSON `meta` and its arrays), written atomically: a crash loses at most the one
    running."""
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)

    atomic_write(path, write)


def load_episode_file(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    with np.load(path, allow_pickle=False) as data:
        return json.loads(str(data["meta"])), {k: data[k] for k in data.files if k != "meta"}


def claim_episode_dir(out: Path, settings: dict) -> None:
    """Mark `out`'s episode directory as holding a run with `settings`; one left by an interrupted run with
    other settings (the reset protocol's seeds among them) is an error, so a resumed run never mixes two."""
    settings = {**settings, "env_seeds": ENV_SEEDS}
    settings_file = Path(out) / EPISODES_DIR / "settings.json"
    if settings_file.is_file() and json.loads(settings_file.read_text()) != settings:
        raise ConfigError(f"{out} holds episodes of an interrupted run with other settings "
                         f"({settings_file.read_text()}); use another --out or delete {settings_file.parent}")
    settings_file.parent.mkdir(parents=True, exist_ok=True)
    settings_file.write_text(json.dumps(settings))


def config_record(cfg) -> dict:
    """A run's config as its summary stores it (JSON types), with the reset protocol's seed rule: a recording
    under another rule holds other fixture layouts."""
    return json.loads(json.dumps({**asdict(cfg), "env_seeds": ENV_SEEDS}, default=str))


def finished_run(summary_file: Path, cfg, tool: str) -> dict | None:
    """The summary of a finished run in this output directory with the same settings (worker count and the
    spelling of `out` aside), or None when there is none; a finished run with other settings is an error, so a
    rerun of `make demo` after a crash reuses the recordings and two recordings never mix."""
    if not summary_file.is_file():
        return None
    done = json.loads(summary_file.read_text())
    ignored = {"workers", "out"}
    same = {k: v for k, v in done["config"].items() if k not in ignored} == \
        {k: v for k, v in config_record(cfg).items() if k not in ignored}
    missing = [t["file"] for t in done["tasks"].values() if "file" in t and not Path(t["file"]).is_file()]
    if not same or missing:
        why = f"missing files {missing}" if same else f"other settings ({done['config']})"
        raise ConfigError(f"{summary_file.parent} holds a finished {tool} run with {why}; use another --out or "
                         f"delete {summary_file.parent}")
    print(f"[{tool}] {summary_file.parent} already holds this run ({summary_file.name}); nothing to do "
          f"(delete the directory to run again)", flush=True)
    return done


def requested_init_states(first_init: int, episodes: int) -> list[int]:
    """Init states first_init .. first_init + episodes - 1 of every task, checked against the task's count."""
    if first_init < 0 or first_init + episodes > INIT_STATES_PER_TASK:
        raise ConfigError(f"init states {first_init}..{first_init + episodes - 1} requested; "
                         f"each task has 0..{INIT_STATES_PER_TASK - 1}")
    return list(range(first_init, first_init + episodes))


def run_per_task(worker, cfg, init_indices: list[int]) -> list[tuple[int, list]]:
    """`worker(cfg, task_index, init_indices_part)` for every task of `cfg`, its init states split evenly among
    `cfg.workers` processes; (task_index, the worker's output) per part, in order."""
    parts = [chunk.tolist() for chunk in np.array_split(np.array(init_indices, dtype=int), max(1, cfg.workers))
             if len(chunk)]
    jobs = [(cfg, t, part) for t in cfg.tasks for part in parts]
    if cfg.workers > 1:
        # spawn, not fork: each worker opens its own MuJoCo/EGL context.
        with mp.get_context("spawn").Pool(cfg.workers) as pool:
            outputs = pool.starmap(worker, jobs)
    else:
        outputs = [worker(*job) for job in jobs]
    return [(task_index, output) for (_, task_index, _), output in zip(jobs, outputs)]
