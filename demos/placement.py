"""Where pick-and-place episodes leave their object: `python -m demos.placement --suite S --task T (--policy CKPT
| --demos FILE)`.

For a task whose BDDL goal is one On(object, target), each episode's end is reported as the object's position
minus the target's (cm, world x / y / z), and the step and eef height at which the gripper last opened (and how
often it did): what tells a placement that missed its target from one never attempted, and a bias common to the
misses from scatter.
A policy's episodes run in this process, one environment, with the evaluator's agent, instructions and
per-episode sampler seeds; a batched `worlddit eval` rounds its floats differently and the closed loop can
amplify that, so one episode's outcome may differ from an evaluation's; like the evaluator, it first refuses a
simulator that does not reproduce LIBERO's init states. A recording's episodes are read, through the checked
reader of LIBERO files, from their saved MuJoCo states, each in init state 0's scene layout (the recording does not
name its init states). One JSON line per episode on stdout, then a summary line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from common.errors import UserError
from demos.record import pick_and_place_objects, place_position
from simulator.protocol import GRIPPER_CLOSE


def object_offset_cm(env) -> list[float]:
    """The goal's object minus its target (3,), world frame, in cm; `env` a `simulator.LiberoEnv`."""
    obj, target = pick_and_place_objects(env)
    return np.round(100 * (place_position(env, obj) - place_position(env, target)), 2).tolist()


class ReleaseTracker:
    """The commanded gripper's close -> open switches: the last one's step and eef height (m) and how many there
    were (a policy may let go, grasp at nothing and let go again); None before any."""

    def __init__(self):
        self.closed, self.release = False, None

    def update(self, step: int, gripper_action: float, eef_z: float) -> None:
        if gripper_action == GRIPPER_CLOSE:
            self.closed = True
        elif self.closed:
            count = 1 + (self.release["count"] if self.release else 0)
            self.closed, self.release = False, {"step": step, "eef_z": round(float(eef_z), 4), "count": count}


def policy_placements(checkpoint: Path, suite: str, task: int, inits: list[int], seed: int = 0,
                      device: str = "auto", max_steps: Optional[int] = None, image_weights: Optional[Path] = None,
                      text_encoder: Optional[str] = None, allow_sim_drift: bool = False) -> Iterator[dict]:
    """Roll the checkpoint out from each init state (for the suite's step limit unless `max_steps`); one record
    per episode. `image_weights` / `text_encoder` stand in for encoder files that have moved, and
    `allow_sim_drift` lets a drifted simulator run, as in `worlddit eval`."""
    import torch

    from common.devices import resolve_device
    from evaluation.agent import Agent
    from evaluation.results import Episode
    from evaluation.runner import instructed_as_trained, load_checkpoint_and_encoders
    from evaluation.workers import SimulatorEnv
    from simulator import fingerprint

    fingerprint.precheck(suite, [task], allow_sim_drift)
    device = resolve_device(device)
    policy, meta, image_encoder, text_encoder = load_checkpoint_and_encoders(checkpoint, device, image_weights,
                                                                             text_encoder)
    agent = Agent(policy, image_encoder, text_encoder, torch.device(device))
    env = SimulatorEnv(suite, task)
    try:
        libero = env.libero
        info = libero.task
        for init in inits:
            [episode] = instructed_as_trained([Episode(suite, task, info.name, info.language, init)], meta)
            obs, success, release = env.reset(init), False, ReleaseTracker()
            agent.start(0, episode.language, episode.seed(seed))
            for step in range(max_steps or libero.max_steps):
                agent.observe({0: obs})
                [(action, _)] = agent.act([0]).values()
                release.update(step, action[6], obs["ee"][2])
                obs, success = env.step(action)
                if success:
                    break
            yield {"init": init, "success": success, "steps": step + 1, "release": release.release,
                   "offset_cm": object_offset_cm(libero)}
    finally:
        env.close()


def demo_placements(path: Path, suite: str, task: int) -> Iterator[dict]:
    """Each recorded demonstration's last state; one record per demonstration, in demo order."""
    from pipeline.sources.libero_hdf5 import LiberoFile, LiberoFormatError
    from simulator import LiberoEnv

    recording = LiberoFile(path)
    with LiberoEnv(suite, task, render=False) as env:
        state_size = len(env.sim_state())
        for name in recording.demo_keys:
            demo = recording.load(name, ("actions", "ee_states"))
            release = ReleaseTracker()
            for step, (action, ee) in enumerate(zip(demo.actions, demo.ee_states)):
                release.update(step, action[6], ee[2])
            state = recording.last_sim_state(name)
            if len(state) != state_size:
                raise LiberoFormatError(f"{path}: data/{name}/states: {len(state)} values, but {suite} task {task}'s "
                                        f"scene has {state_size}: a recording of another task?")
            env.observe(state, 0)
            yield {"demo": name, "success": bool(env.raw._check_success()), "steps": len(demo.actions),
                   "release": release.release, "offset_cm": object_offset_cm(env)}


def summarize(records: list[dict]) -> dict:
    """Episodes, successes, and over all and over the failures alone: the mean / std of the offsets (cm) and the
    mean eef height at the release (m, over the episodes that released)."""
    def stats(rows):
        offsets = np.array([r["offset_cm"] for r in rows]).reshape(-1, 3)
        if not len(offsets):
            return None
        heights = [r["release"]["eef_z"] for r in rows if r["release"]]
        return {"n": len(offsets), "mean_cm": offsets.mean(0).round(2).tolist(),
                "std_cm": offsets.std(0).round(2).tolist(),
                "mean_xy_distance_cm": round(float(np.linalg.norm(offsets[:, :2], axis=1).mean()), 2),
                "release_eef_z": round(float(np.mean(heights)), 4) if heights else None}
    return {"episodes": len(records), "successes": sum(r["success"] for r in records), "all": stats(records),
            "failures": stats([r for r in records if not r["success"]])}


def _inits(text: str) -> list[int]:
    """"0..5" or "0,2,7" -> init indices."""
    if ".." in text:
        first, last = (int(t) for t in text.split(".."))
        return list(range(first, last + 1))
    return [int(t) for t in text.split(",")]


def main(argv: Optional[list[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True)
    parser.add_argument("--task", type=int, required=True, help="task index within the suite")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--policy", type=Path, help="checkpoint folder (stage two's checkpoints/last)")
    source.add_argument("--demos", type=Path, help="a recorded `<TASK_NAME>_demo.hdf5`")
    parser.add_argument("--inits", default="0..4", help="init states of the policy's episodes: 0..4 or 0,2,7")
    parser.add_argument("--seed", type=int, default=0, help="the evaluation's seed (`worlddit eval --seed`)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--image-weights", type=Path, help="the policy's MAE weights, where they have moved")
    parser.add_argument("--text-encoder", help="the policy's text encoder folder, where it has moved")
    parser.add_argument("--allow-sim-drift", action="store_true",
                        help="run a policy on a simulator that does not reproduce LIBERO's init states")
    args = parser.parse_args(argv)
    records = (policy_placements(args.policy, args.suite, args.task, _inits(args.inits), args.seed, args.device,
                                 image_weights=args.image_weights, text_encoder=args.text_encoder,
                                 allow_sim_drift=args.allow_sim_drift)
               if args.policy else demo_placements(args.demos, args.suite, args.task))
    kept = []
    try:
        for record in records:
            print(json.dumps(record), flush=True)
            kept.append(record)
    except UserError as e:
        raise SystemExit(f"error: {e}") from None
    print(json.dumps({"summary": summarize(kept)}), flush=True)


if __name__ == "__main__":
    main()
