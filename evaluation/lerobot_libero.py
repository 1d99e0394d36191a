"""LeRobot's LIBERO environment on this project's simulator package: the init-state shim.

LeRobot loads a task's init states with `torch.load(<init_states>/<problem_folder>/<task>.pruned_init)`; the
simulator package ships them as `.pruned_init.npz`. `write_libero_config(out)` writes each task's init states,
exactly as the package's own loader returns them, as the file LeRobot expects, and a LIBERO `config.yaml` whose
`init_states` points at them; every other LIBERO path keeps the package's default. Run LeRobot with
`LIBERO_CONFIG_PATH=out`: nothing of LeRobot or of the package is patched.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path
from typing import Iterable

from common.files import atomic_write, atomic_write_text
from common.progress import progress
from simulator.protocol import SUITES

CONFIG_FILE, INIT_STATES = "config.yaml", "init_states"


def write_libero_config(out: Path, suites: Iterable[str] = SUITES) -> Path:
    """Converted init states of every task of `suites` under out/init_states, and out/config.yaml; -> out."""
    import torch
    from libero.libero import benchmark

    out = Path(out)
    root = out / INIT_STATES
    for suite in progress(list(suites), desc="init states", unit="suite"):
        with contextlib.redirect_stdout(io.StringIO()):  # it prints the task order it applies
            bench = benchmark.get_benchmark_dict()[suite](task_order_index=0)
        for i, task in enumerate(bench.tasks):
            path = root / task.problem_folder / task.init_states_file
            path.parent.mkdir(parents=True, exist_ok=True)
            states = bench.get_task_init_states(i)
            atomic_write(path, lambda tmp: torch.save(states, tmp))
    atomic_write_text(out / CONFIG_FILE, f"{INIT_STATES}: {root.resolve()}\n")
    return out
