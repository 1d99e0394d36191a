"""`lerobot-eval --policy.path=DIR` runs an exported tiny checkpoint for one short episode of libero_spatial task 0
on this project's simulator package, through the init-state shim (`worlddit lerobot-libero-config`), unpatched."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from evaluation.lerobot_libero import write_libero_config
from simulator.protocol import CAMERA_SIZE

STEPS = 6


@pytest.mark.timeout(900)
def test_one_episode_of_lerobot_eval(exported, tmp_path):
    shim = write_libero_config(tmp_path / "libero", suites=["libero_spatial"])
    out = tmp_path / "eval"
    command = [str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={exported}", "--policy.device=cpu",
               "--policy.suite=libero_spatial",
               "--env.type=libero", "--env.task=libero_spatial", "--env.task_ids=[0]",
               f"--env.observation_height={CAMERA_SIZE}", f"--env.observation_width={CAMERA_SIZE}",
               f"--env.episode_length={STEPS}", "--eval.n_episodes=1", "--eval.batch_size=1", "--seed=0",
               f"--output_dir={out}"]
    env = {**os.environ, "LIBERO_CONFIG_PATH": str(shim), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=850)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    (task,) = info["per_task"]
    assert (task["task_group"], task["task_id"], len(task["metrics"]["successes"])) == ("libero_spatial", 0, 1)
    assert info["overall"]["n_episodes"] == 1
