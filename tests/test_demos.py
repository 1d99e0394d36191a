"""The scripted-expert recorder: the expert succeeds, recorded files follow the raw LIBERO layout, and a
recording starts from exactly the frame the evaluator sees."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from demos.expert import GraspPlan, PickPlaceExpert
from demos.record import (DemoDataConfig, action_noise_seed, pick_and_place_objects, place_position, rollout,
                          write_task_file)
from pipeline.sources.libero_hdf5 import LiberoFile
from simulator import LiberoEnv, frames_from_obs, state_from_obs

pytestmark = pytest.mark.sim


def test_expert_succeeds_without_rendering_and_runs_on_after_success():
    with LiberoEnv("libero_spatial", 0, render=False) as env:
        result = rollout(env, 0, GraspPlan())
        longer = rollout(env, 0, GraspPlan(), steps_after_success=5)
    assert result.success and result.steps <= env.max_steps and result.demo is None
    assert result.length == result.steps
    assert longer.success and (longer.steps, longer.length) == (result.steps, result.steps + 5)


def test_noise_is_executed_and_reproducible():
    def final_state(noise, seed):
        rollout(env, 1, GraspPlan(), noise=noise, seed=seed, max_steps=6)
        return env.sim_state()

    with LiberoEnv("libero_spatial", 0, render=False) as env:
        noisy = final_state(0.3, action_noise_seed(0, 0, 1))
        np.testing.assert_array_equal(final_state(0.3, action_noise_seed(0, 0, 1)), noisy)  # probe == recording
        assert not np.allclose(final_state(0.0, action_noise_seed(0, 0, 1)), noisy)
        assert not np.allclose(final_state(0.3, action_noise_seed(1, 0, 1)), noisy)


def test_rendering_does_not_change_the_physics():
    """The recorder records the first grasp offset at once and probes without rendering only when it fails:
    both rely on a rendered run repeating a non-rendered one's states exactly."""
    def final_state(env):
        rollout(env, 2, GraspPlan(), noise=0.3, seed=action_noise_seed(0, 0, 2), max_steps=8)
        return env.sim_state()

    with LiberoEnv("libero_spatial", 0, render=False) as probe, LiberoEnv("libero_spatial", 0) as renderer:
        np.testing.assert_array_equal(final_state(renderer), final_state(probe))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short rendered recording (a few steps: the layout, not the task, is under test) written to disk."""
    with LiberoEnv("libero_spatial", 0) as env:
        demo = rollout(env, 3, GraspPlan(), noise=0.3, seed=action_noise_seed(0, 0, 3), max_steps=4).demo
        path = write_task_file(tmp_path_factory.mktemp("raw"), env.task, [demo, demo])
    return path, demo


def test_recorded_file_has_the_raw_libero_layout(recorded):
    path, demo = recorded
    assert path.name == "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate_demo.hdf5"
    T = 4
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert set(data.attrs) == {"env_name", "problem_info", "macros_image_convention", "bddl_file_name",
                                   "bddl_file_content", "env_args", "num_demos", "total"}
        assert data.attrs["macros_image_convention"] == "opengl" and data.attrs["num_demos"] == 2
        assert data.attrs["total"] == 2 * T and data.attrs["env_name"] == "Libero_Tabletop_Manipulation"
        info = json.loads(data.attrs["problem_info"])
        # the BDDL's words, as LIBERO records them (its task.language says "pick up the black bowl ...")
        assert info["language_instruction"] == ("pick the akita black bowl between the plate and the ramekin and "
                                                "place it on the plate")
        assert info["problem_name"] == "libero_tabletop_manipulation"
        assert "(:goal" in data.attrs["bddl_file_content"]
        assert json.loads(data.attrs["env_args"])["env_kwargs"]["camera_heights"] == 128
        g = data["demo_0"]
        expected = {
            "obs/agentview_rgb": ((T, 128, 128, 3), np.uint8), "obs/eye_in_hand_rgb": ((T, 128, 128, 3), np.uint8),
            "obs/ee_states": ((T, 6), np.float64), "obs/ee_pos": ((T, 3), np.float64),
            "obs/ee_ori": ((T, 3), np.float64), "obs/gripper_states": ((T, 2), np.float64),
            "obs/joint_states": ((T, 7), np.float64), "actions": ((T, 7), np.float64),
            "states": ((T, 92), np.float64), "robot_states": ((T, 9), np.float64),
            "rewards": ((T,), np.uint8), "dones": ((T,), np.uint8),
        }
        for key, (shape, dtype) in expected.items():
            assert (g[key].shape, g[key].dtype) == (shape, dtype), key
        assert list(g["dones"][()]) == [0, 0, 0, 1]
        assert g.attrs["num_samples"] == T and g.attrs["init_state"].shape == (92,)
        np.testing.assert_array_equal(g.attrs["init_state"], g["states"][0])
        assert g.attrs["model_file"].startswith("<mujoco")
        np.testing.assert_array_equal(g["obs/ee_states"][()], np.hstack([g["obs/ee_pos"][()], g["obs/ee_ori"][()]]))
        # robot_states = gripper qpos, eef pos, eef quat (LIBERO's order)
        np.testing.assert_array_equal(g["robot_states"][:, :2], g["obs/gripper_states"][()])
        np.testing.assert_array_equal(g["robot_states"][:, 2:5], g["obs/ee_pos"][()])
    assert LiberoFile(path).demo_keys == ["demo_0", "demo_1"]  # stage one's reader accepts it


def test_first_recorded_frame_is_the_evaluators_first_frame_and_labels_are_clean(recorded):
    path, _ = recorded
    with LiberoEnv("libero_spatial", 0) as evaluator_env:  # a fresh env, as an evaluator worker builds it
        obs = evaluator_env.reset(3)
        expert = PickPlaceExpert(*pick_and_place_objects(evaluator_env), GraspPlan())
        clean_first_action = expert.act(obs, place_position(evaluator_env, expert.place_target))
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        frames, state = frames_from_obs(obs), state_from_obs(obs)
        np.testing.assert_array_equal(g["obs/agentview_rgb"][0], frames["primary"])
        np.testing.assert_array_equal(g["obs/eye_in_hand_rgb"][0], frames["wrist"])
        np.testing.assert_array_equal(g["obs/ee_states"][0], state["ee"])
        np.testing.assert_array_equal(g["obs/gripper_states"][0], state["gripper"])
        np.testing.assert_array_equal(g["actions"][0], clean_first_action)  # recorded with noise=0.3


def test_finished_episodes_survive_a_crash_and_are_not_recorded_again(recorded, tmp_path):
    from demos.record import DemoEpisode, _load_episode, _record_init_states, _save_episode
    from demos.runs import episode_file

    _, demo = recorded
    result = DemoEpisode(0, 7, True, 0.045, 1, 3.0, 30.0, len(demo.actions))
    _save_episode(episode_file(tmp_path, 0, 7), result, demo)
    loaded_result, loaded = _load_episode(episode_file(tmp_path, 0, 7))
    assert loaded_result == result and loaded.model_file == demo.model_file
    np.testing.assert_array_equal(loaded.agentview_rgb, demo.agentview_rgb)
    # A rerun finds init state 7 done: no simulator is built, the saved result comes back.
    assert _record_init_states(DemoDataConfig("libero_spatial", tmp_path), 0, [7]) == [result]


def test_the_first_offset_is_recorded_at_once_and_the_others_probed_only_when_it_fails(recorded, tmp_path,
                                                                                     monkeypatch):
    import demos.record as record

    _, demo = recorded
    offsets, calls = record.GRASP_OFFSETS_Y, []

    class Env:  # stands in for LiberoEnv: only whether it renders matters here
        def __init__(self, suite, task_index, render=True):
            self.render = render

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

    def fake_rollout(env, init_index, plan, **kwargs):  # init 0: the first offset works; init 1: the third
        calls.append((init_index, env.render, plan.grasp_offset_y))
        success = plan.grasp_offset_y == offsets[0 if init_index == 0 else 2]
        return record.Rollout(success, 4, 4, demo if env.render else None)

    monkeypatch.setattr(record, "LiberoEnv", Env)
    monkeypatch.setattr(record, "rollout", fake_rollout)
    results = record._record_init_states(DemoDataConfig("libero_spatial", tmp_path), 0, [0, 1])
    assert calls == [(0, True, offsets[0]),
                     (1, True, offsets[0]), (1, False, offsets[1]), (1, False, offsets[2]), (1, True, offsets[2])]
    assert [(r.success, r.grasp_offset_y, r.probe_tries) for r in results] == [(True, offsets[0], 1),
                                                                                (True, offsets[2], 3)]
    assert results[0].probe_seconds == 0


def test_frames_rendered_from_a_non_rendered_runs_states_match_the_recorded_frames(recorded):
    """demo-frames renders states of a non-rendering run in a second env. robosuite samples a stepped env's
    cameras inside the control step, `observe` at its end, so the frames may differ by a fraction of one step's
    motion, never by a whole step's."""
    _, demo = recorded  # init 3, noise 0.3, 4 steps

    def diff(a, b):
        return np.abs(a.astype(int) - b.astype(int)).mean()

    with LiberoEnv("libero_spatial", 0, render=False) as probe, LiberoEnv("libero_spatial", 0) as renderer:
        run = rollout(probe, 3, GraspPlan(), noise=0.3, seed=action_noise_seed(0, 0, 3), max_steps=4, state_stride=3)
        assert len(run.sim_states) == 2  # before steps 0 and 3
        first, fourth = (frames_from_obs(renderer.observe(state, 3)) for state in run.sim_states)
    assert diff(first["primary"], demo.agentview_rgb[0]) < 0.05  # at rest after settling: nearly equal
    for view, key in (("primary", "agentview_rgb"), ("wrist", "eye_in_hand_rgb")):
        recorded_frames = getattr(demo, key)
        one_step = diff(recorded_frames[3], recorded_frames[2])
        assert diff(fourth[view], recorded_frames[3]) < 0.4 * one_step, view



def test_a_finished_recording_is_reused_and_one_with_other_settings_refused(recorded, tmp_path):
    from demos.record import record_demos
    from demos.runs import config_record

    path, _ = recorded
    cfg = DemoDataConfig("libero_spatial", tmp_path, episodes=2, workers=2)
    summary = {"config": config_record(cfg), "tasks": {"t": {"file": str(path)}}}
    (tmp_path / "demo_data_summary.json").write_text(json.dumps(summary))
    # same settings (another worker count): returned as is, no simulator built
    assert record_demos(DemoDataConfig("libero_spatial", tmp_path, episodes=2, workers=1)) == summary
    with pytest.raises(ValueError, match="other settings"):
        record_demos(DemoDataConfig("libero_spatial", tmp_path, episodes=2, noise=0.2))
    summary["tasks"]["t"]["file"] = str(tmp_path / "gone.hdf5")
    (tmp_path / "demo_data_summary.json").write_text(json.dumps(summary))
    with pytest.raises(ValueError, match="missing files"):
        record_demos(cfg)


def test_rendered_frames_survive_a_crash_and_are_not_rendered_again(tmp_path):
    from demos.frames import DemoFramesConfig, record_frames
    from demos.runs import EPISODES_DIR, claim_episode_dir, episode_file, save_episode_file
    from pipeline.sources.libero_hdf5 import read_frames_file

    # An interrupted run left init state 5 rendered (two frame pairs) and init state 6 failed (none).
    settings = {"suite": "libero_spatial", "stride": 4, "steps_after_success": 10}
    claim_episode_dir(tmp_path, settings)
    pairs = {"agentview_rgb": np.full((2, 128, 128, 3), 7, np.uint8),
             "eye_in_hand_rgb": np.full((2, 128, 128, 3), 9, np.uint8)}
    save_episode_file(episode_file(tmp_path, 0, 5), {"init_index": 5}, pairs)
    save_episode_file(episode_file(tmp_path, 0, 6), {"init_index": 6},
                      {k: np.zeros((0, 128, 128, 3), np.uint8) for k in pairs})
    with pytest.raises(ValueError, match="other settings"):
        record_frames(DemoFramesConfig("libero_spatial", tmp_path, episodes=2, first_init=5, stride=2))
    # The rerun renders nothing (no simulator is built) and writes the saved frames.
    summary = record_frames(DemoFramesConfig("libero_spatial", tmp_path, episodes=2, first_init=5))
    (task,) = summary["tasks"].values()
    assert task["init_indices"] == [5] and task["frames"] == 2
    frames, _ = read_frames_file(task["file"])
    for key, value in pairs.items():
        np.testing.assert_array_equal(frames[key], value)
    assert not (tmp_path / EPISODES_DIR).exists()
