"""The simulator wrapper: task lookup, protocol reset, frames and the shared state function."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulator import IMAGE_CONVENTION, LiberoEnv, frames_from_obs, init_states, list_tasks, quat_to_axis_angle
from simulator import state_from_obs
from simulator.protocol import CAMERA_SIZE, INIT_STATES_PER_TASK, MAX_POLICY_STEPS

S = math.sqrt(0.5)


@pytest.mark.parametrize("quat_xyzw, expected", [
    ((0, 0, 0, 1), (0, 0, 0)),  # identity
    ((0, 0, 0, -1), (0, 0, 0)),  # identity, other sign
    ((0, 0, S, S), (0, 0, math.pi / 2)),  # 90 deg about z
    ((1, 0, 0, 0), (math.pi, 0, 0)),  # 180 deg about x: the Panda gripper pointing down
    ((0, 0, S, -S), (0, 0, 1.5 * math.pi)),  # w < 0 is not folded: angle 2 acos(w), as robosuite/LIBERO
    ((0, 2, 0, 2), (0, math.pi / 2, 0)),  # not unit: normalized first
    ((1e-9, 0, 0, 1), (2e-9, 0, 0)),  # w ~ 1: small-angle limit, no precision loss
])
def test_quat_to_axis_angle_hand_checked(quat_xyzw, expected):
    np.testing.assert_allclose(quat_to_axis_angle(quat_xyzw), expected, atol=1e-15, rtol=1e-9)


def test_quat_to_axis_angle_matches_robosuite_on_random_quats():
    from robosuite.utils.transform_utils import quat2axisangle

    for q in np.random.default_rng(0).normal(size=(200, 4)):
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(quat_to_axis_angle(q), quat2axisangle(q.copy()), atol=1e-12)


def test_suites_and_tasks():
    for suite in MAX_POLICY_STEPS:
        tasks = list_tasks(suite)
        assert len(tasks) == (90 if suite == "libero_90" else 10)
        assert [t.index for t in tasks] == list(range(len(tasks)))
        assert all(t.bddl_file.is_file() for t in tasks)
    task = list_tasks("libero_spatial")[0]
    assert task.name == "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"
    assert task.language == "pick up the black bowl between the plate and the ramekin and place it on the plate"
    assert task.problem_name == "libero_tabletop_manipulation"
    assert init_states("libero_spatial", 0).shape[0] == INIT_STATES_PER_TASK


def test_image_convention_is_robosuites(monkeypatch):
    from robosuite import macros

    assert macros.IMAGE_CONVENTION == IMAGE_CONVENTION == "opengl"
    monkeypatch.setattr(macros, "IMAGE_CONVENTION", "opencv")  # as a macros_private.py may set it
    with pytest.raises(RuntimeError, match="'opencv' image convention"):
        LiberoEnv("libero_spatial", 0, render=False)


@pytest.fixture(scope="module")
def env():
    with LiberoEnv("libero_spatial", 0) as env:
        yield env


@pytest.fixture(scope="module")
def first_obs(env):
    return env.reset(0)


@pytest.mark.sim
def test_env_builds(env, first_obs):
    assert env.task.index == 0 and env.max_steps == 220
    assert env.sim_state().shape == env.init_states.shape[1:]
    frames = frames_from_obs(first_obs)
    assert set(frames) == {"primary", "wrist"}
    for frame in frames.values():
        assert frame.shape == (CAMERA_SIZE, CAMERA_SIZE, 3) and frame.dtype == np.uint8 and frame.std() > 5


@pytest.mark.sim
def test_reset_is_deterministic_after_other_steps(env, first_obs):
    for _ in range(3):
        env.step([1, 0, 0, 0, 0, 0, 1])
    again = env.reset(0)
    for view, frame in frames_from_obs(first_obs).items():
        np.testing.assert_array_equal(frames_from_obs(again)[view], frame)
    for key, value in state_from_obs(first_obs).items():
        np.testing.assert_array_equal(state_from_obs(again)[key], value)


def _fixture_layout(env) -> np.ndarray:
    """Every fixture's body position and quaternion: what LIBERO's init states do not hold."""
    model = env.raw.sim.model
    ids = [model.body_name2id(fixture.root_body) for fixture in env.raw.fixtures_dict.values()]
    return np.concatenate([np.r_[model.body_pos[i], model.body_quat[i]] for i in ids])


@pytest.mark.sim
def test_each_init_state_has_its_own_fixture_layout_whatever_ran_before():
    """The fixtures are placed from env_seed(init index) at every reset: init state 1 stands in one layout after
    init state 0 or after itself, its neighbour in another; resettle (for the fingerprint) gives its objects the
    poses that reset gives them."""
    with LiberoEnv("libero_spatial", 0, render=False) as env:
        env.reset(1)
        layout_1, objects_1 = _fixture_layout(env), env.object_poses()
        env.reset(0)
        layout_0 = _fixture_layout(env)
        env.resettle(1)
        np.testing.assert_array_equal(_fixture_layout(env), layout_1)
        for name, pose in env.object_poses().items():
            np.testing.assert_allclose(pose, objects_1[name], atol=1e-9)
        env.reset(1)
        np.testing.assert_array_equal(_fixture_layout(env), layout_1)
    assert np.abs(layout_0 - layout_1)[:3].max() > 1e-3  # the cabinet stands elsewhere for init state 0


def _rotation_from_axis_angle(v):
    angle = np.linalg.norm(v)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / angle
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


@pytest.mark.sim
def test_state_agrees_with_simulator_and_libero_convention(env, first_obs):
    from robosuite.utils.transform_utils import quat2axisangle

    for _ in range(3):
        env.step([0.3, -0.2, 0.1, 0.05, 0.0, -0.05, -1])
    # A step's observables are sampled a few physics substeps before its end: observe the final state.
    obs = env._env.regenerate_obs_from_state(env.sim_state())
    state = state_from_obs(obs)
    assert {k: v.shape for k, v in state.items()} == {"ee": (6,), "gripper": (2,), "joint": (7,)}
    assert all(v.dtype == np.float64 for v in state.values())
    # LIBERO's ee_states: eef position + robosuite's quat2axisangle of the eef quaternion.
    libero_ee = np.concatenate([obs["robot0_eef_pos"], quat2axisangle(obs["robot0_eef_quat"].copy())])
    np.testing.assert_allclose(state["ee"], libero_ee, atol=1e-12)
    # The simulator's own pose, read from MuJoCo: robosuite's eef position is the grip site, its eef
    # orientation that of the hand body.
    robot, data = env.raw.robots[0], env.raw.sim.data
    np.testing.assert_allclose(state["ee"][:3], data.site_xpos[robot.eef_site_id], atol=1e-9)
    np.testing.assert_allclose(_rotation_from_axis_angle(state["ee"][3:]),
                               data.get_body_xmat(robot.robot_model.eef_name), atol=1e-6)
    np.testing.assert_allclose(state["gripper"], data.qpos[robot._ref_gripper_joint_pos_indexes], atol=1e-12)
    np.testing.assert_allclose(state["joint"], data.qpos[robot._ref_joint_pos_indexes], atol=1e-12)


@pytest.mark.sim
def test_no_render_mode_has_state_but_no_frames():
    with LiberoEnv("libero_spatial", 0, render=False) as env:
        obs = env.reset(0)
        assert "agentview_image" not in obs and state_from_obs(obs)["ee"].shape == (6,)
        assert "akita_black_bowl_1_pos" in obs  # privileged object poses, for the scripted expert
