"""The one LIBERO simulator wrapper, shared by the evaluator (stage three) and the demo recorder.

Protocol constants live in `simulator.protocol`; everything else a caller needs is re-exported here.
"""

import logging
import multiprocessing
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before MuJoCo is first imported
if multiprocessing.current_process().name != "MainProcess":  # set before a spawned child imports anything
    # robosuite warns at import that it has no private macro file (harmless: the defaults are the protocol's);
    # the main process has said so once, its simulator workers need not repeat it.
    logging.getLogger("robosuite_logs").addFilter(lambda record: "macro" not in record.getMessage())

from simulator.libero_env import LiberoEnv  # noqa: E402
from simulator.observation import frames_from_obs, quat_to_axis_angle, state_from_obs  # noqa: E402
from simulator.protocol import IMAGE_CONVENTION  # noqa: E402
from simulator.tasks import TaskInfo, init_states, list_tasks, task_info  # noqa: E402

__all__ = [
    "IMAGE_CONVENTION", "LiberoEnv", "TaskInfo", "frames_from_obs", "init_states", "list_tasks",
    "quat_to_axis_angle", "state_from_obs", "task_info",
]
