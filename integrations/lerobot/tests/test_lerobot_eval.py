"""`lerobot-eval --policy.path=DIR` runs an exported tiny checkpoint for short episodes of libero_spatial task 0
on this project's simulator package, through the init-state shim (`worlddit lerobot-libero-config`), unpatched,
and executes the actions this project's own loop executes in its simulator on the same init states: the second
episode as well, whose scene (its fixtures' layout) LeRobot seeds apart from the first. They agree within 1e-6,
and bit for bit once the state's axis-angle is computed as LeRobot computes it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from evaluation.agent import Agent
from evaluation.compare import load_result
from evaluation.lerobot_libero import write_libero_config
from evaluation.results import Episode
from model.io import load_policy
from pipeline.encoders import load_encoders
from simulator import LiberoEnv, frames_from_obs, state_from_obs
from simulator.protocol import CAMERA_SIZE

SUITE, STEPS, EPISODES, TOLERANCE = "libero_spatial", 6, 2, 1e-6


# lerobot-eval's own main, with the actions the plugin hands it logged (its --eval.recording cannot record
# LIBERO's nested observations in LeRobot 0.6.1: feature names with '/').
DRIVER = """
import json, sys
from lerobot.scripts import lerobot_eval
from lerobot_policy_worlddit.modeling_worlddit import WorldDiTPolicy
log, select = [], WorldDiTPolicy.select_action
def logged(self, batch, **kwargs):
    action = select(self, batch, **kwargs)
    log.append(action.tolist())
    return action
WorldDiTPolicy.select_action = logged
out, sys.argv = sys.argv[1], ["lerobot-eval", *sys.argv[2:]]
try:
    lerobot_eval.main()
finally:
    open(out, "w").write(json.dumps(log))
"""


def lerobot_eval(exported: Path, out: Path, shim: Path) -> tuple[dict, np.ndarray]:
    """EPISODES episodes of task 0 (init states 0, 1, ...) -> (eval_info.json, the (episodes, steps, 7) actions
    they executed)."""
    args = [f"--policy.path={exported}", "--policy.device=cpu", f"--policy.suite={SUITE}", "--env.type=libero",
            f"--env.task={SUITE}", "--env.task_ids=[0]", f"--env.observation_height={CAMERA_SIZE}",
            f"--env.observation_width={CAMERA_SIZE}", f"--env.episode_length={STEPS}", f"--eval.n_episodes={EPISODES}",
            "--eval.batch_size=1", "--seed=0", f"--output_dir={out}"]
    env = {**os.environ, "LIBERO_CONFIG_PATH": str(shim), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log = out.parent / "actions.json"
    result = subprocess.run([sys.executable, "-c", DRIVER, str(log), *args], env=env, capture_output=True, text=True,
                            timeout=850)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    executed = np.array(json.loads(log.read_text()))[:, 0]
    return json.loads((out / "eval_info.json").read_text()), executed.reshape(EPISODES, -1, executed.shape[-1])


def lerobot_axis_angle(quat: np.ndarray) -> np.ndarray:
    """The end effector's axis-angle as LeRobot's LIBERO env processor computes it (float32 arithmetic)."""
    from lerobot.processor.env_processor import LiberoProcessorStep

    return LiberoProcessorStep()._quat2axisangle(torch.from_numpy(np.asarray(quat)[None]))[0].double().numpy()


def native_actions(checkpoint: Path, task, init_index: int, lerobot_state: bool = False) -> np.ndarray:
    """`worlddit eval`'s loop for the same episode: this project's simulator, observation functions and Agent;
    with `lerobot_state`, the state's axis-angle taken as LeRobot takes it instead of in float64."""
    policy, meta = load_policy(checkpoint, "cpu")
    image, text = load_encoders(meta["encoders"], "cpu", meta["encoders"]["compute_dtype"])
    agent = Agent(policy, image, text, torch.device("cpu"))
    episode = Episode(SUITE, 0, task.name, task.language, init_index)
    agent.start(0, meta["cache"]["instructions"][task.name], episode.seed(0))
    actions = []
    with LiberoEnv(SUITE, 0) as env:
        obs = env.reset(init_index)
        for _ in range(STEPS):
            state = state_from_obs(obs)
            if lerobot_state:
                state["ee"] = np.concatenate([state["ee"][:3], lerobot_axis_angle(obs["robot0_eef_quat"])])
            agent.observe({0: {**frames_from_obs(obs), "ee": state["ee"], "gripper": state["gripper"]}})
            actions.append(agent.act([0])[0][0])
            obs, _, done, _ = env.step(actions[-1])
            if done:
                break
    return np.stack(actions)


@pytest.mark.timeout(900)
def test_lerobot_eval_executes_the_native_actions_episode_by_episode(exported, checkpoint, task, tmp_path):
    info, executed = lerobot_eval(exported, tmp_path / "eval", write_libero_config(tmp_path / "libero", [SUITE]))
    (result,) = info["per_task"]
    assert (result["task_group"], result["task_id"], len(result["metrics"]["successes"])) == (SUITE, 0, EPISODES)
    want = np.stack([native_actions(checkpoint, task, init_index) for init_index in range(EPISODES)])
    assert executed.shape == want.shape == (EPISODES, STEPS, 7)
    for init_index in range(EPISODES):
        assert np.abs(executed[init_index] - want[init_index]).max() <= TOLERANCE, f"init state {init_index}"
    assert np.abs(np.diff(want[0, :, :6], axis=0)).max() > 1e-3  # not a constant action
    # The one difference left is the state's float32 axis-angle: with LeRobot's, the actions are LeRobot's bit for bit.
    same_state = np.stack([native_actions(checkpoint, task, i, lerobot_state=True) for i in range(EPISODES)])
    np.testing.assert_array_equal(executed, same_state)
    summary, outcomes = load_result(tmp_path / "eval")  # what `worlddit compare` reads of LeRobot's own file
    assert (summary["suite"], summary["episodes"], summary["tasks"][0]["task_name"]) == (SUITE, EPISODES, task.name)
    assert outcomes == {(0, k): bool(ok) for k, ok in enumerate(result["metrics"]["successes"])}
