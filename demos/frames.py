"""`worlddit demo-frames`: camera frames of the clean scripted expert, for pretraining the demo's image encoder.

An encoder learns from frames alone, without actions, so no demonstration is recorded: the expert runs in a
non-rendering environment (physics only), its grasp offset found as the recorder finds it, and every
`stride`-th MuJoCo state of the successful run is rendered by a second environment set to that state, instead
of rendering every step (rendering is most of a rendered step's cost). One `<TASK_NAME>_frames.hdf5` per task. Each init
state's frames are saved as it finishes, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import ConfigError, UserError
from demos.record import find_plan
from demos.runs import (EPISODES_DIR, claim_episode_dir, config_record, episode_file, finished_run,
                        load_episode_file, requested_init_states, run_per_task, save_episode_file)
from pipeline.sources.libero_hdf5 import FRAME_KEYS, FRAMES_SUFFIX, write_frames_file
from simulator import IMAGE_CONVENTION, LiberoEnv, frames_from_obs, task_info
from simulator.protocol import CAMERA_SIZE


class ExpertFailed(UserError, RuntimeError):
    """The scripted expert succeeded from none of a task's init states: there are no frames to render."""


@dataclass
class DemoFramesConfig:
    """`worlddit demo-frames`: the clean expert's camera frames, for pretraining the demo's image encoder."""

    suite: str  # LIBERO suite
    out: Path  # one `<TASK_NAME>_frames.hdf5` per task
    tasks: list[int] = field(default_factory=lambda: [0])  # task indices within the suite
    episodes: int = 40  # per task: init states first_init .. first_init + episodes - 1
    first_init: int = 0
    stride: int = 4  # render every n-th state of each run
    workers: int = 1  # processes that split the init states
    steps_after_success: int = 10  # as the recorder: the release is in the frames too


def _render_init_states(cfg: DemoFramesConfig, task_index: int, init_indices: list[int]) -> None:
    """Worker: render the frames of each init state not yet done and save them as it finishes (no frames when
    the expert failed); init states saved by an earlier (interrupted) run are skipped."""
    todo = [i for i in init_indices if not episode_file(cfg.out, task_index, i).is_file()]
    if not todo:
        return
    with LiberoEnv(cfg.suite, task_index, render=False) as probe_env, LiberoEnv(cfg.suite, task_index) as renderer:
        for init_index in todo:
            t0 = time.perf_counter()
            offset, tries, run = find_plan(probe_env, init_index, steps_after_success=cfg.steps_after_success,
                                           state_stride=cfg.stride)
            t1 = time.perf_counter()
            frames = [frames_from_obs(renderer.observe(state, init_index)) for state in (run.sim_states if run else [])]
            arrays = {"agentview_rgb": [f["primary"] for f in frames], "eye_in_hand_rgb": [f["wrist"] for f in frames]}
            arrays = {key: np.stack(v) if v else np.zeros((0, CAMERA_SIZE, CAMERA_SIZE, 3), np.uint8)
                      for key, v in arrays.items()}
            save_episode_file(episode_file(cfg.out, task_index, init_index),
                              {"init_index": init_index, "grasp_offset_y": offset, "probe_tries": tries}, arrays)
            print(f"[demo-frames] task {task_index} init {init_index}: "
                  f"{len(frames) if run else 'expert FAILED, no'} frame pairs (offset {offset}, {tries} tries, "
                  f"{t1 - t0:.1f}s probe + {time.perf_counter() - t1:.1f}s render)", flush=True)


def record_frames(cfg: DemoFramesConfig) -> dict:
    """Render every task of `cfg` to `out/<TASK_NAME>_frames.hdf5`; returns (and writes) a summary."""
    out = Path(cfg.out)
    if (done := finished_run(out / "demo_frames_summary.json", cfg, "demo-frames")) is not None:
        return done
    init_indices = requested_init_states(cfg.first_init, cfg.episodes)
    if cfg.stride < 1:
        raise ConfigError(f"stride must be >= 1, got {cfg.stride}")
    out.mkdir(parents=True, exist_ok=True)
    claim_episode_dir(out, {"suite": cfg.suite, "stride": cfg.stride, "steps_after_success": cfg.steps_after_success})
    run_per_task(_render_init_states, cfg, init_indices)
    written = {}
    for task_index in cfg.tasks:
        task = task_info(cfg.suite, task_index)
        runs = [load_episode_file(episode_file(out, task_index, i)) for i in init_indices]
        used = [meta["init_index"] for meta, arrays in runs if len(arrays[FRAME_KEYS[0]])]
        if not used:
            raise ExpertFailed(f"{task.name}: the expert failed from every init state; no frames")
        frames = {key: np.concatenate([arrays[key] for _, arrays in runs]) for key in FRAME_KEYS}
        path = out / f"{task.name}{FRAMES_SUFFIX}"
        write_frames_file(path, frames, image_convention=IMAGE_CONVENTION,
                          attrs={"suite": cfg.suite, "task_index": task_index, "init_indices": used,
                                 "failed_init_indices": sorted(set(init_indices) - set(used)),
                                 "stride": cfg.stride, "source": "clean scripted expert (worlddit demo-frames)"})
        written[task.name] = {"file": str(path), "frames": len(frames["agentview_rgb"]), "init_indices": used}
        print(f"[demo-frames] {task.name}: {len(frames['agentview_rgb'])} frame pairs from {len(used)}/{len(runs)} "
              f"init states -> {path}", flush=True)
    result = {"config": config_record(cfg), "tasks": written}
    (out / "demo_frames_summary.json").write_text(json.dumps(result, indent=1))
    shutil.rmtree(out / EPISODES_DIR, ignore_errors=True)  # every init state is in its task file now
    return result
