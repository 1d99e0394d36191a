"""`worlddit demo-data`: record scripted-expert demonstrations as raw LIBERO HDF5 files, one per task.

Per init state, the first grasp offset is run with rendering and recorded at once (it works from almost every
init state); only when it fails does a fast non-rendered probe try the other offsets, and the first that works
is run again with rendering. Rendering does not change the physics, so a rendered run repeats its probe. Every
run goes through `simulator.LiberoEnv`, so the first recorded frame is exactly the one the evaluator sees for
that init state. Only successful episodes are kept.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from demos.expert import GraspPlan, PickPlaceExpert
from demos.runs import (EPISODES_DIR, claim_episode_dir, config_record, episode_file, finished_run,
                        load_episode_file, requested_init_states, run_per_task, save_episode_file)
from pipeline.sources.libero_hdf5 import RawDemo, write_libero_file
from simulator import IMAGE_CONVENTION, LiberoEnv, TaskInfo, frames_from_obs, state_from_obs, task_info
from simulator.libero_env import env_class_name, env_kwargs
from simulator.protocol import CAMERA_SIZE

# Rim offsets the probe tries, in this order: the bowl's rim polygon and its yaw make the best one vary.
GRASP_OFFSETS_Y = (0.045, 0.04, 0.05, 0.035, 0.055)


@dataclass
class DemoDataConfig:
    """`worlddit demo-data`: which tasks and init states the scripted expert demonstrates, with what noise."""

    suite: str  # LIBERO suite
    out: Path  # one `<TASK_NAME>_demo.hdf5` per task, in LIBERO's raw layout
    tasks: list[int] = field(default_factory=lambda: [0])  # task indices within the suite
    episodes: int = 50  # per task: init states first_init .. first_init + episodes - 1 are tried
    first_init: int = 0
    workers: int = 1  # processes that split the init states
    noise: float = 0.0  # std of Gaussian noise added to the executed position action; labels stay clean
    seed: int = 0  # noise seed
    # Steps recorded after the environment reports success (the expert keeps releasing): without them the
    # gripper's opening, which ends an episode, appears only at the tail of the last few action chunks.
    steps_after_success: int = 10


@dataclass
class Rollout:
    success: bool
    steps: int  # up to and including the step that succeeded (all steps when it did not)
    length: int  # steps executed: `steps` plus those after success
    demo: RawDemo | None  # only when recorded (rendered env)
    sim_states: list[np.ndarray] = field(default_factory=list)  # every `state_stride`-th state, when asked


def pick_and_place_objects(env: LiberoEnv) -> tuple[str, str]:
    """(object, target) of a task whose BDDL goal is a single On(object, target): all of libero_spatial, the
    bowl's tasks of libero_goal (the stove, the cabinet top, the plate)."""
    goal = env.raw.parsed_problem["goal_state"]
    if len(goal) != 1 or goal[0][0] != "on":
        raise NotImplementedError(f"{env.task.name}: the scripted expert handles a single On(a, b) goal, "
                                  f"not {goal}")
    return goal[0][1], goal[0][2]


def place_position(env: LiberoEnv, name: str) -> np.ndarray:
    """World position (3,) of a BDDL goal's object or fixture region (a region is a MuJoCo site)."""
    return np.array(env.raw.object_states_dict[name].get_geom_state()["pos"])


def action_noise_seed(seed: int, task_index: int, init_index: int) -> list[int]:
    """Per-episode noise stream: the probe and the recording see the same noise, whatever the worker split."""
    return [seed, task_index, init_index]


def rollout(env: LiberoEnv, init_index: int, plan: GraspPlan, *, noise: float = 0.0, seed=0,
            max_steps: int | None = None, steps_after_success: int = 0, state_stride: int = 0) -> Rollout:
    """Run the expert from init state `init_index` until success (then `steps_after_success` more) or
    `max_steps`; with a rendering env, also record the episode; with `state_stride`, keep the MuJoCo state
    before every `state_stride`-th action. `steps` counts the steps up to success."""
    obs = env.reset(init_index)
    expert = PickPlaceExpert(*pick_and_place_objects(env), plan)
    rng = np.random.default_rng(seed)
    steps: list[tuple[dict, np.ndarray, np.ndarray]] = []  # (obs_t, sim state_t, clean action_t)
    sim_states: list[np.ndarray] = []
    rewards, success_at, steps_left = [], None, max_steps or env.max_steps
    while steps_left > 0:
        action = expert.act(obs, place_position(env, expert.place_target))
        executed = action.copy()
        if noise > 0:
            executed[:3] = np.clip(action[:3] + rng.normal(0.0, noise, 3), -1.0, 1.0)
        if env.render:
            steps.append((obs, env.sim_state(), action))
        if state_stride and len(rewards) % state_stride == 0:
            sim_states.append(env.sim_state())
        obs, reward, done, _ = env.step(executed)
        rewards.append(reward)
        steps_left -= 1
        if done and success_at is None:
            success_at, steps_left = len(rewards), steps_after_success
    demo = _raw_demo(env, steps, rewards) if env.render else None
    return Rollout(success=success_at is not None, steps=success_at or len(rewards), length=len(rewards), demo=demo,
                   sim_states=sim_states)


def _raw_demo(env: LiberoEnv, steps, rewards) -> RawDemo:
    """LIBERO's per-step record: observation before each action, the action, the MuJoCo state."""
    frames = [frames_from_obs(obs) for obs, _, _ in steps]
    states = [state_from_obs(obs) for obs, _, _ in steps]
    ee = np.stack([s["ee"] for s in states])
    sim_states = np.stack([s for _, s, _ in steps])
    dones = np.zeros(len(steps), np.uint8)
    dones[-1] = 1
    return RawDemo(
        agentview_rgb=np.stack([f["primary"] for f in frames]),
        eye_in_hand_rgb=np.stack([f["wrist"] for f in frames]),
        ee_states=ee, ee_pos=ee[:, :3], ee_ori=ee[:, 3:],
        gripper_states=np.stack([s["gripper"] for s in states]),
        joint_states=np.stack([s["joint"] for s in states]),
        actions=np.stack([a for _, _, a in steps]),
        states=sim_states,
        # LIBERO's robot_states: gripper qpos (2), eef position (3), eef quaternion xyzw (4).
        robot_states=np.stack([np.concatenate([o["robot0_gripper_qpos"], o["robot0_eef_pos"], o["robot0_eef_quat"]])
                               for o, _, _ in steps]),
        rewards=np.asarray(rewards, np.uint8), dones=dones,
        init_state=sim_states[0], model_file=env.model_xml(),
    )


def write_task_file(out_dir: Path, task: TaskInfo, demos: list[RawDemo], camera_size: int = CAMERA_SIZE) -> Path:
    """One task's demos as `<TASK_NAME>_demo.hdf5` with the attributes LIBERO's create_dataset.py writes."""
    from libero.libero.envs.bddl_utils import get_problem_info

    env_name = env_class_name(task)
    problem_info = get_problem_info(str(task.bddl_file))  # its language is the BDDL's, as LIBERO records it
    path = Path(out_dir) / f"{task.name}_demo.hdf5"
    write_libero_file(
        path, demos, env_name=env_name, problem_info=problem_info, bddl_file_name=str(task.bddl_file),
        bddl_file_content=task.bddl_file.read_text(encoding="utf-8"),
        env_args={"type": 1, "env_name": env_name, "problem_name": task.problem_name,
                  "bddl_file": str(task.bddl_file), "env_kwargs": env_kwargs(task, camera_size)},
        image_convention=IMAGE_CONVENTION,
    )
    return path


@dataclass
class DemoEpisode:
    task_index: int
    init_index: int
    success: bool
    grasp_offset_y: float | None  # the offset recorded, None when no offset worked
    probe_tries: int  # offsets tried, the first (rendered) one included
    probe_seconds: float  # the non-rendered tries of the other offsets (0 when the first worked)
    record_seconds: float  # the rendered runs
    steps: int


def _save_episode(path: Path, result: DemoEpisode, demo: RawDemo | None) -> None:
    arrays = {} if demo is None else {f.name: np.asarray(getattr(demo, f.name)) for f in fields(RawDemo)}
    save_episode_file(path, asdict(result), arrays)


def _load_episode(path: Path) -> tuple[DemoEpisode, RawDemo | None]:
    meta, arrays = load_episode_file(path)
    result = DemoEpisode(**meta)
    demo = RawDemo(**{f.name: arrays[f.name] for f in fields(RawDemo)}) if result.success else None
    if demo is not None:
        demo.model_file = str(demo.model_file)
    return result, demo


def find_plan(probe_env: LiberoEnv, init_index: int, offsets: tuple[float, ...] = GRASP_OFFSETS_Y,
              **kwargs) -> tuple[float | None, int, Rollout | None]:
    """The first of `offsets` with which the expert succeeds from `init_index` (non-rendered tries):
    (offset or None, tries, the successful rollout or None). kwargs go to `rollout`."""
    for tries, offset in enumerate(offsets, start=1):
        result = rollout(probe_env, init_index, GraspPlan(grasp_offset_y=offset), **kwargs)
        if result.success:
            return offset, tries, result
    return None, len(offsets), None


def _record_init_states(cfg: DemoDataConfig, task_index: int, init_indices: list[int]) -> list[DemoEpisode]:
    """Worker: probe and record a run of init states of one task, each saved as it finishes; init states
    already saved by an earlier (interrupted) run are skipped."""
    out = Path(cfg.out)
    todo = [i for i in init_indices if not episode_file(out, task_index, i).is_file()]
    if not todo:
        return [_load_episode(episode_file(out, task_index, i))[0] for i in init_indices]
    with LiberoEnv(cfg.suite, task_index, render=False) as probe_env, LiberoEnv(cfg.suite, task_index) as record_env:
        for init_index in todo:
            noise = dict(noise=cfg.noise, seed=action_noise_seed(cfg.seed, task_index, init_index))
            record = dict(noise, steps_after_success=cfg.steps_after_success)
            chosen, tries, probe_seconds = GRASP_OFFSETS_Y[0], 1, 0.0
            t0 = time.perf_counter()
            recorded = rollout(record_env, init_index, GraspPlan(grasp_offset_y=chosen), **record)
            if not recorded.success:
                t1 = time.perf_counter()
                chosen, more, _ = find_plan(probe_env, init_index, GRASP_OFFSETS_Y[1:], **noise)
                probe_seconds, tries = time.perf_counter() - t1, tries + more
                recorded = None if chosen is None else rollout(record_env, init_index,
                                                                 GraspPlan(grasp_offset_y=chosen), **record)
            record_seconds = time.perf_counter() - t0 - probe_seconds
            success = recorded is not None and recorded.success  # a rerun that fails its probe is not kept
            result = DemoEpisode(task_index, init_index, success, chosen, tries, probe_seconds, record_seconds,
                                 recorded.steps if recorded else 0)
            _save_episode(episode_file(out, task_index, init_index), result, recorded.demo if success else None)
            print(f"[demo-data] task {task_index} init {init_index}: "
                  f"{'recorded' if success else 'FAILED'} (offset {chosen}, {tries} tries, "
                  f"{result.steps} steps, {probe_seconds:.1f}s probe + {record_seconds:.1f}s record)",
                  flush=True)
    return [_load_episode(episode_file(out, task_index, i))[0] for i in init_indices]


def record_demos(cfg: DemoDataConfig) -> dict:
    """Record every task of `cfg`; writes one HDF5 per task and `demo_data_summary.json`; returns the summary."""
    out = Path(cfg.out)
    if (done := finished_run(out / "demo_data_summary.json", cfg, "demo-data")) is not None:
        return done
    init_indices = requested_init_states(cfg.first_init, cfg.episodes)
    out.mkdir(parents=True, exist_ok=True)
    claim_episode_dir(out, {"suite": cfg.suite, "noise": cfg.noise, "seed": cfg.seed,
                            "steps_after_success": cfg.steps_after_success})
    results = [r for _, output in run_per_task(_record_init_states, cfg, init_indices) for r in output]
    summary = {"config": config_record(cfg), "tasks": {}}
    for task_index in cfg.tasks:
        task = task_info(cfg.suite, task_index)
        mine = sorted((r for r in results if r.task_index == task_index), key=lambda r: r.init_index)
        recorded = [r.init_index for r in mine if r.success]
        entry = {"name": task.name, "recorded_init_indices": recorded,
                 "failed_init_indices": [r.init_index for r in mine if not r.success],
                 "episodes": [asdict(r) for r in mine]}
        if recorded:  # demos in init-state order: demo_i is the i-th recorded init state
            demos = [_load_episode(episode_file(out, task_index, i))[1] for i in recorded]
            entry["file"] = str(write_task_file(out, task, demos))
        summary["tasks"][task.name] = entry
        print(f"[demo-data] {task.name}: {len(recorded)}/{len(mine)} episodes recorded", flush=True)
    (out / "demo_data_summary.json").write_text(json.dumps(summary, indent=1))
    shutil.rmtree(out / EPISODES_DIR, ignore_errors=True)  # every episode is in its task file now
    return summary
