"""The plugin under LeRobot acts as `worlddit eval`'s agent does: the same raw simulator observations, once through
this project's observation functions into the native Agent, once through LeRobot's own path (the LIBERO env's
observation layout, preprocess_observation, the LIBERO env processor, the exported policy processors), give the
same actions and chunks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from evaluation.agent import Agent
from evaluation.results import Episode
from model.io import load_policy
from pipeline.encoders import load_encoders
from simulator import frames_from_obs, state_from_obs
from simulator.protocol import CAMERA_SIZE

ENVS, STEPS, TOLERANCE = 2, 8, 1e-6


def raw_observations(rng, step: int) -> list[dict]:
    """Robosuite observations of ENVS environments: upside-down renders, eef pose, finger positions."""
    out = []
    for _ in range(ENVS):
        quat = np.array([1.0, 0.0, 0.0, 0.0]) + 0.2 * rng.normal(size=4)  # x, y, z, w: the gripper pointing down
        out.append({"agentview_image": rng.integers(0, 256, (CAMERA_SIZE, CAMERA_SIZE, 3), dtype=np.uint8),
                    "robot0_eye_in_hand_image": rng.integers(0, 256, (CAMERA_SIZE, CAMERA_SIZE, 3), dtype=np.uint8),
                    "robot0_eef_pos": rng.normal(size=3) * 0.2, "robot0_eef_quat": quat / np.linalg.norm(quat),
                    "robot0_gripper_qpos": np.array([0.03, -0.03]) + 0.001 * step, "robot0_joint_pos": np.zeros(7)})
    return out


def as_lerobot_env_obs(raw: list[dict]) -> dict:
    """What LeRobot's vectorized LiberoEnv returns for these observations (its _format_raw_obs, stacked)."""
    def stack(key):
        return np.stack([r[key] for r in raw])

    return {"pixels": {"image": stack("agentview_image"), "image2": stack("robot0_eye_in_hand_image")},
            "robot_state": {"eef": {"pos": stack("robot0_eef_pos"), "quat": stack("robot0_eef_quat"),
                                    "mat": np.zeros((ENVS, 3, 3))},
                            "gripper": {"qpos": stack("robot0_gripper_qpos"), "qvel": np.zeros((ENVS, 2))},
                            "joints": {"pos": stack("robot0_joint_pos"), "vel": np.zeros((ENVS, 7))}}}


def load_lerobot_policy(exported, *overrides: str):
    """The exported folder as lerobot-eval loads it (policy, its processors, the LIBERO env's processors)."""
    config = PreTrainedConfig.from_pretrained(exported, cli_overrides=["--device=cpu", *overrides])
    policy = get_policy_class("worlddit").from_pretrained(exported, config=config)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(exported),
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    env_pre, env_post = make_env_pre_post_processors(LiberoEnvConfig(task="libero_spatial"), policy.config)
    return policy, pre, post, env_pre, env_post


@pytest.fixture
def lerobot_policy(exported):
    """A fresh load per test: its episodes draw their sampler seeds from the config's seed, as a fresh agent does."""
    return load_lerobot_policy(exported)


def lerobot_step(stack, raw: list[dict], task: str, chunk: bool = False):
    policy, pre, post, env_pre, env_post = stack
    observation = preprocess_observation(as_lerobot_env_obs(raw))
    observation["task"] = [task] * ENVS
    observation = pre(env_pre(observation))
    if chunk:
        return policy.predict_action_chunk(observation).numpy()
    with torch.inference_mode():
        action = post(policy.select_action(observation))
    return env_post({"action": action})["action"].numpy()


def native_agent(checkpoint) -> Agent:
    policy, meta = load_policy(checkpoint, "cpu")
    image, text = load_encoders(meta["encoders"], "cpu", meta["encoders"]["compute_dtype"])
    return Agent(policy, image, text, torch.device("cpu"))


def native_observations(raw: list[dict]) -> dict[int, dict]:
    out = {}
    for slot, r in enumerate(raw):
        state = state_from_obs(r)
        out[slot] = {**frames_from_obs(r), "ee": state["ee"], "gripper": state["gripper"]}
    return out


def worst_difference(checkpoint, stack, task, instruction, episodes: int = 2, seed_of=lambda rollout, slot: None
                     ) -> float:
    """The largest difference between the plugin's actions and the native agent's over `episodes` rollouts of
    ENVS environments; `seed_of(rollout, slot)` is the seed the native agent starts that episode with."""
    agent, rng = native_agent(checkpoint), np.random.default_rng(0)
    worst = 0.0
    for rollout in range(episodes):
        stack[0].reset()
        for slot in range(ENVS):
            agent.start(slot, instruction, seed_of(rollout, slot))
        for step in range(STEPS):
            raw = raw_observations(rng, step)
            got = lerobot_step(stack, raw, task.language)
            agent.observe(native_observations(raw))
            acted = agent.act(list(range(ENVS)))
            want = np.stack([acted[slot][0] for slot in range(ENVS)])
            assert got.shape == (ENVS, 7) and got.dtype == np.float64
            np.testing.assert_array_equal(np.abs(got[:, 6]), 1.0)  # the gripper binarized, as executed
            assert np.abs(want[:, :6]).max() > 1e-2  # the actions are not trivially zero
            worst = max(worst, float(np.abs(got - want).max()))
    return worst


def test_actions_equal_the_native_agents_over_two_episodes(checkpoint, lerobot_policy, task, instruction):
    """LeRobot names the task by LIBERO's words; the plugin instructs with the trained ones, as `worlddit eval`."""
    assert worst_difference(checkpoint, lerobot_policy, task, instruction) <= TOLERANCE


def test_with_the_suite_each_episode_is_seeded_as_worlddit_eval_seeds_it(checkpoint, exported, task, instruction):
    """`--policy.suite` given, episode (rollout r, env i) is init state r * B + i of the task (LeRobot's LIBERO
    env), and its sampler noise is the one `worlddit eval` draws for that episode."""
    stack = load_lerobot_policy(exported, "--suite=libero_spatial")

    def seed_of(rollout, slot):
        return Episode("libero_spatial", task.index, task.name, task.language, rollout * ENVS + slot).seed(0)

    assert worst_difference(checkpoint, stack, task, instruction, seed_of=seed_of) <= TOLERANCE


def test_the_comparison_sees_the_image_orientation(checkpoint, exported, task, instruction):
    """Frames taken as upside down (LeRobot hands them over upright) move the actions far beyond the tolerance:
    the equality above is not a network that ignores its images."""
    stack = load_lerobot_policy(exported, "--image_convention=opengl")
    assert worst_difference(checkpoint, stack, task, instruction, episodes=1) > 1e3 * TOLERANCE


def test_chunks_equal_the_native_agents(checkpoint, lerobot_policy, task, instruction):
    agent, rng = native_agent(checkpoint), np.random.default_rng(1)
    lerobot_policy[0].reset()
    for slot in range(ENVS):
        agent.start(slot, instruction)
    for step in range(3):
        raw = raw_observations(rng, step)
        got = lerobot_step(lerobot_policy, raw, task.language, chunk=True)
        agent.observe(native_observations(raw))
        want = agent.predict(list(range(ENVS)))
        assert got.shape == (ENVS, 7, 7)
        assert np.abs(got - want).max() <= TOLERANCE


def test_training_through_lerobot_names_worlddit_train(lerobot_policy):
    with pytest.raises(NotImplementedError, match="worlddit train"):
        lerobot_policy[0].forward({})
