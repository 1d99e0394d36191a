"""Synthetic raw LIBERO-format files (smooth random images, finite low-dimensional arrays) for tests and
benchmarks: the real layout, written through the real writer, with no download."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.sources.libero_hdf5 import RawDemo, write_libero_file


def synthetic_demo(rng: np.random.Generator, length: int, size: int = 128) -> RawDemo:
    """A demo with smooth random images and finite low-dimensional arrays of the LIBERO shapes."""
    base = rng.integers(0, 256, (2, 8, 8, 3)).astype(np.float32)
    drift = np.linspace(0, 1, length, dtype=np.float32)[:, None, None, None]
    def frames(b):
        small = np.clip(b[None] + 60 * drift * rng.standard_normal((1, 8, 8, 3)), 0, 255).astype(np.uint8)
        return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_LINEAR) for f in small])

    ee = rng.standard_normal((length, 6))
    return RawDemo(
        agentview_rgb=frames(base[0]), eye_in_hand_rgb=frames(base[1]), ee_states=ee, ee_pos=ee[:, :3],
        ee_ori=ee[:, 3:], gripper_states=rng.uniform(-0.04, 0.04, (length, 2)),
        joint_states=rng.standard_normal((length, 7)),
        actions=np.concatenate([rng.uniform(-1, 1, (length, 6)), np.sign(rng.uniform(-1, 1, (length, 1)))], 1),
        states=rng.standard_normal((length, 20)), robot_states=rng.standard_normal((length, 9)),
        rewards=np.eye(1, length, length - 1, dtype=np.uint8)[0],
        dones=np.eye(1, length, length - 1, dtype=np.uint8)[0],
        init_state=rng.standard_normal(20), model_file="<mujoco/>")


def write_task(path: Path, demos: list[RawDemo], instruction: str) -> Path:
    write_libero_file(path, demos, env_name="Libero_Tabletop_Manipulation",
                      problem_info={"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite",
                                    "language_instruction": instruction},
                      bddl_file_name=f"{path.stem}.bddl", bddl_file_content="(define (problem x))",
                      env_args={"type": 1, "env_name": "Libero_Tabletop_Manipulation", "env_kwargs": {}})
    return path


def make_raw_suite(root: Path, lengths: list[list[int]], seed: int = 0) -> Path:
    """One file per task; lengths[t] lists the demo lengths of task t."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    for t, task_lengths in enumerate(lengths):
        write_task(root / f"TASK_{t}_pick_thing_{t}_demo.hdf5", [synthetic_demo(rng, n) for n in task_lengths],
                   f"pick up thing {t} and place it")
    return root
