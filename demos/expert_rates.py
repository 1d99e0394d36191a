"""The scripted expert's success per task, physics only: `python -m demos.expert_rates --suite S --tasks 1,4,8`.

Each init state is tried as the recorder tries it (`find_plan`: the grasp offsets in turn, no rendering), so the
rate is the share of init states `worlddit demo-data` records. One JSON line per init state on stdout, then
one summary line per task.
"""

from __future__ import annotations

import argparse
import json
import time

from demos.record import find_plan
from simulator import LiberoEnv


def task_rates(suite: str, task_index: int, init_indices: list[int]) -> dict:
    """{"task", "name", "succeeded", "failed", "rate"} over `init_indices`; prints one line per init state."""
    succeeded, failed = [], []
    with LiberoEnv(suite, task_index, render=False) as env:
        for init_index in init_indices:
            t0 = time.perf_counter()
            offset, tries, run = find_plan(env, init_index)
            (succeeded if run else failed).append(init_index)
            print(json.dumps({"task": task_index, "init": init_index, "success": run is not None, "offset": offset,
                              "tries": tries, "steps": run.steps if run else None,
                              "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
        name = env.task.name
    return {"task": task_index, "name": name, "succeeded": succeeded, "failed": failed,
            "rate": len(succeeded) / max(1, len(init_indices))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--tasks", default="1,4,8", help="comma-separated task indices")
    parser.add_argument("--first-init", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=50, help="init states per task from --first-init")
    args = parser.parse_args()
    inits = list(range(args.first_init, args.first_init + args.episodes))
    for task_index in (int(t) for t in args.tasks.split(",")):
        print(json.dumps({"summary": task_rates(args.suite, task_index, inits)}), flush=True)


if __name__ == "__main__":
    main()
