"""The one LIBERO environment wrapper: construction, the protocol's reset, stepping and clean shutdown."""

from __future__ import annotations

from typing import Optional

import numpy as np

from common.errors import UserError

from simulator.protocol import (
    CAMERA_SIZE, CAMERAS, CONTROLLER, IMAGE_CONVENTION, SETTLE_ACTION, SETTLE_STEPS, env_seed,
)
from simulator.tasks import TaskInfo, init_states, suite_info, task_info


def env_kwargs(task: TaskInfo, camera_size: int = CAMERA_SIZE, render: bool = True) -> dict:
    """Keyword arguments of LIBERO's ControlEnv for `task`; the recorder stores them in the HDF5 `env_args`."""
    return dict(
        bddl_file_name=str(task.bddl_file),
        controller=CONTROLLER,
        camera_names=list(CAMERAS.values()),
        camera_heights=camera_size,
        camera_widths=camera_size,
        use_camera_obs=render,
        has_offscreen_renderer=render,
    )


def env_class_name(task: TaskInfo) -> str:
    """LIBERO's environment class for the task's BDDL problem (the HDF5 `env_name`)."""
    from libero.libero.envs import TASK_MAPPING

    return TASK_MAPPING[task.problem_name].__name__


class ImageConventionError(UserError, RuntimeError):
    """robosuite is configured to render in another image convention than the protocol's."""


class LiberoEnv:
    """One LIBERO task. `reset(init_index)` puts the scene in the protocol's first state for that init state.

    render=False builds no renderer and returns no camera frames (a step then costs the physics alone): for
    probing plans with privileged information. Close it explicitly (or use `with`): robosuite's
    render context otherwise dies in a destructor after EGL is gone and prints a traceback at exit.
    """

    def __init__(self, suite: str, task_index: int, camera_size: int = CAMERA_SIZE, render: bool = True):
        from libero.libero.envs.env_wrapper import ControlEnv
        from robosuite import macros

        if macros.IMAGE_CONVENTION != IMAGE_CONVENTION:  # a macros_private.py can change it
            raise ImageConventionError(f"robosuite renders in the {macros.IMAGE_CONVENTION!r} image convention "
                                       f"(robosuite.macros.IMAGE_CONVENTION), but the protocol and LIBERO's data use "
                                       f"{IMAGE_CONVENTION!r}: set it back in robosuite's macros_private.py")

        self.suite = suite
        self.task: TaskInfo = task_info(suite, task_index)
        self.init_states = init_states(suite, task_index)
        self.render = render
        self.env_kwargs = env_kwargs(self.task, camera_size, render)
        self._env = ControlEnv(**self.env_kwargs)
        self._scene_of: Optional[int] = None  # the init state whose layout the scene stands in; None before a reset

    @property
    def max_steps(self) -> int:
        """Policy steps allowed per episode in this suite (settle steps not counted)."""
        return suite_info(self.suite).max_steps

    def object_poses(self) -> dict[str, np.ndarray]:
        """Every movable object's world pose, (7,) position then quaternion (w, x, y, z), by BDDL name."""
        data, body = self.raw.sim.data, self.raw.obj_body_id
        return {name: np.concatenate([data.body_xpos[body[name]], data.body_xquat[body[name]]])
                for name in self.raw.objects_dict}

    @property
    def raw(self):
        """The robosuite environment, for privileged information (object poses, the MuJoCo sim)."""
        return self._env.env

    def reset(self, init_index: int) -> dict:
        """Seed (`env_seed`), rebuild, load init state `init_index`, settle; returns the observation the policy
        sees first."""
        return self._reset_scene(init_index, hard=True)

    def resettle(self, init_index: int) -> dict:
        """`reset(init_index)` without rebuilding the scene: robosuite's soft reset (MuJoCo's data cleared, its
        solver warm start included; the fixtures placed anew from the same seed), the init state loaded and
        settled: the objects settle as after `reset` (to rounding) at a sixth of its cost, for settling many init
        states of one task (`simulator.fingerprint`). The robot's controller is not rebuilt, so its joints settle
        a little apart: not for episodes."""
        return self._reset_scene(init_index, hard=self._scene_of is None)

    def _reset_scene(self, init_index: int, hard: bool) -> dict:
        """Seed for `init_index`, reset (a hard one rebuilds the scene), load the init state and settle."""
        self._env.seed(env_seed(init_index))
        self.raw.hard_reset = hard
        try:
            self._env.reset()
        finally:
            self.raw.hard_reset = True
        self._scene_of = init_index
        return self._settle(init_index)

    def _settle(self, init_index: int) -> dict:
        if not 0 <= init_index < len(self.init_states):
            raise IndexError(f"init_index {init_index} outside 0..{len(self.init_states) - 1}")
        obs = self._env.set_init_state(self.init_states[init_index])
        for _ in range(SETTLE_STEPS):
            obs, _, _, _ = self._env.step(np.array(SETTLE_ACTION))
        return obs

    def step(self, action) -> tuple[dict, float, bool, dict]:
        """One control step; `done` is True when the task's goal holds (LIBERO's success)."""
        return self._env.step(np.asarray(action, dtype=np.float64))

    def observe(self, sim_state: np.ndarray, init_index: int) -> dict:
        """The observation of MuJoCo state `sim_state` of an episode from init state `init_index` (another env's
        `sim_state()` of the same task), without stepping: frames of a non-rendering rollout are rendered here
        from its states. The state does not hold the fixtures, so the scene is first reset into that init state's
        layout unless it stands in it (a LIBERO scene never reset does not render a state as a reset one does)."""
        if self._scene_of != init_index:
            self.reset(init_index)
        return self._env.regenerate_obs_from_state(sim_state)

    def sim_state(self) -> np.ndarray:
        """Flattened MuJoCo state (LIBERO's `states` row)."""
        return self._env.get_sim_state()

    def model_xml(self) -> str:
        return self.raw.sim.model.get_xml()

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> "LiberoEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
