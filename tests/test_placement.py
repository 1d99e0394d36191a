"""`demos.placement`: where an episode leaves its object, read from a live rollout or a recording's states."""

from __future__ import annotations

from dataclasses import replace

import h5py
import numpy as np
import pytest

from common.errors import UserError
from demos.expert import GraspPlan
from demos.placement import ReleaseTracker, demo_placements, object_offset_cm, policy_placements, summarize
from demos.record import action_noise_seed, rollout, write_task_file
from pipeline.sources.libero_hdf5 import LiberoFile, LiberoFormatError
from pipeline.synthetic import synthetic_demo, write_task
from simulator import LiberoEnv
from simulator.protocol import GRIPPER_CLOSE, GRIPPER_OPEN
from test_eval_sim import checkpoint  # noqa: F401  (the tiny random checkpoint fixture)


def test_the_release_is_the_last_close_to_open_switch():
    tracker = ReleaseTracker()
    tracker.update(0, GRIPPER_OPEN, 1.0)  # open before anything was grasped: not a release
    assert tracker.release is None
    for step, (gripper, z) in enumerate([(GRIPPER_CLOSE, 0.9), (GRIPPER_OPEN, 0.95), (GRIPPER_OPEN, 0.96),
                                         (GRIPPER_CLOSE, 0.97), (GRIPPER_OPEN, 0.98)], start=1):
        tracker.update(step, gripper, z)
    assert tracker.release == {"step": 5, "eef_z": 0.98, "count": 2}


def test_summary_separates_the_failures():
    rows = [{"success": True, "offset_cm": [0.0, 0.0, 0.4], "release": {"step": 9, "eef_z": 0.95}},
            {"success": False, "offset_cm": [3.0, -4.0, 1.0], "release": {"step": 9, "eef_z": 1.05}},
            {"success": False, "offset_cm": [5.0, 0.0, 1.0], "release": None}]
    summary = summarize(rows)
    assert (summary["episodes"], summary["successes"]) == (3, 1)
    assert summary["failures"]["mean_cm"] == [4.0, -2.0, 1.0]
    assert summary["failures"]["mean_xy_distance_cm"] == 5.0 and summary["failures"]["release_eef_z"] == 1.05
    assert summary["all"]["release_eef_z"] == 1.0


def _states_replaced(path, states=None, link=None, time_shape=None):
    """demo_0's `states` rewritten as `states`, as an external link to `link`, or as an HDF5 time type (no numpy
    equivalent) of `time_shape`."""
    with h5py.File(path, "a") as f:
        del f["data/demo_0/states"]
        if time_shape is not None:
            h5py.h5d.create(f.id, b"data/demo_0/states", h5py.h5t.UNIX_D32LE, h5py.h5s.create_simple(time_shape))
        elif link is None:
            f["data/demo_0/states"] = states
        else:
            f["data/demo_0/states"] = h5py.ExternalLink(str(link), "/data/demo_0/states")


def test_a_recordings_last_state_is_read_through_the_checked_reader(tmp_path):
    demo = synthetic_demo(np.random.default_rng(0), 5, size=8)
    path = write_task(tmp_path / "TASK_0_pick_thing_demo.hdf5", [demo], "pick up thing")
    np.testing.assert_array_equal(LiberoFile(path).last_sim_state("demo_0"), demo.states[-1])
    other = write_task(tmp_path / "other_demo.hdf5", [demo], "pick up thing")
    for states, link, refusal in [(np.where(np.arange(5)[:, None] == 4, np.nan, demo.states), None, "NaN or inf"),
                                  (demo.states[:4], None, r"expected \(5, state size\)"),
                                  (demo.states.astype("S8"), None, "expected"),
                                  (None, other, "external link")]:
        _states_replaced(path, states, link)
        with pytest.raises(LiberoFormatError, match=refusal):
            LiberoFile(path).last_sim_state("demo_0")
    _states_replaced(path, time_shape=demo.states.shape)
    with pytest.raises(LiberoFormatError, match="No NumPy equivalent"):
        LiberoFile(path).last_sim_state("demo_0")


def test_a_policy_is_not_run_on_a_simulator_that_drifted(tmp_path, monkeypatch):
    from simulator import fingerprint

    asked = []

    def refuse(suite, tasks, allow_drift, workers=1):
        asked.append((suite, tasks, allow_drift))
        raise fingerprint.SimulatorDriftError("libero_goal task 8 init state 0: akita_black_bowl_1 settles 6.2 cm")

    monkeypatch.setattr(fingerprint, "precheck", refuse)
    with pytest.raises(UserError, match="settles 6.2 cm"):  # before the (absent) checkpoint is opened
        next(policy_placements(tmp_path / "no_checkpoint", "libero_goal", 8, [0]))
    assert asked == [("libero_goal", [8], False)]


@pytest.mark.sim
def test_a_recordings_offsets_are_read_from_its_last_saved_state(tmp_path):
    """The bowl is moved 5 cm along x in the recording's last saved state only: the offset read back moves with
    it, and the rest matches the live scene the expert's rollout left."""
    noise = dict(noise=0.3, seed=action_noise_seed(0, 0, 3))
    with LiberoEnv("libero_spatial", 0) as env:
        demo = rollout(env, 3, GraspPlan(), max_steps=4, **noise).demo
        rollout(env, 3, GraspPlan(), max_steps=3, **noise)  # the scene of the recording's last saved state
        live = object_offset_cm(env)
        bowl_x = 1 + env.raw.sim.model.get_joint_qpos_addr("akita_black_bowl_1_joint0")[0]  # after the time
        states = demo.states.copy()
        states[-1, bowl_x] += 0.05
        path = write_task_file(tmp_path, env.task, [replace(demo, states=states)])
    [record] = demo_placements(path, "libero_spatial", 0)
    np.testing.assert_allclose(record["offset_cm"], [live[0] + 5.0, *live[1:]], atol=0.01)
    assert record["steps"] == 4 and not record["success"]
    assert record["release"] is None  # the expert is still hovering, gripper open
    _states_replaced(path, states[:, :-1])  # a state of another scene's size
    with pytest.raises(LiberoFormatError, match="a recording of another task"):
        list(demo_placements(path, "libero_spatial", 0))


@pytest.mark.sim
def test_a_policys_episode_reports_its_offset(checkpoint):  # noqa: F811
    [record] = policy_placements(checkpoint, "libero_spatial", 0, [1], device="cpu", max_steps=3)
    assert (record["init"], record["steps"], record["success"]) == (1, 3, False)
    with LiberoEnv("libero_spatial", 0, render=False) as env:
        env.reset(1)
        at_start = object_offset_cm(env)
    # Three steps of a random policy barely move the arm and leave the bowl where it settled.
    np.testing.assert_allclose(record["offset_cm"], at_start, atol=0.05)
