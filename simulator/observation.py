"""Simulator observation -> raw camera frames and robot state.

These are the only functions that read a robosuite observation dict: the demo recorder writes their output
into LIBERO HDF5 files and the evaluator feeds it to the policy, so training data and live inputs agree.
"""

from __future__ import annotations

import numpy as np

from simulator.protocol import CAMERAS


def quat_to_axis_angle(quat_xyzw) -> np.ndarray:
    """robosuite (x, y, z, w) quaternion -> axis * angle, the convention of LIBERO's `ee_states`.

    Same values as robosuite's `transform_utils.quat2axisangle` (angle = 2 acos(w) in [0, 2 pi], no sign
    canonicalization, so the data convention is LIBERO's), but computed as 2 atan2(|xyz|, w), which stays
    accurate where w ~ +-1 and acos loses precision; a rotation with |xyz| ~ 0 is the identity -> zeros.
    """
    q = np.asarray(quat_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q)
    sin_half = np.linalg.norm(q[:3])
    if sin_half < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(sin_half, q[3])
    return q[:3] * (angle / sin_half)


def frames_from_obs(obs: dict) -> dict[str, np.ndarray]:
    """{"primary", "wrist"}: (H, W, 3) uint8, raw, upside down ('opengl'), exactly as LIBERO stores them."""
    return {view: np.ascontiguousarray(obs[f"{camera}_image"], dtype=np.uint8) for view, camera in CAMERAS.items()}


def state_from_obs(obs: dict) -> dict[str, np.ndarray]:
    """{"ee": (6,) eef position + axis-angle, "gripper": (2,) finger qpos, "joint": (7,) arm qpos}, float64.

    "ee" is LIBERO's `ee_states`, "gripper" its `gripper_states`, "joint" its `joint_states`.
    """
    eef_pos = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
    return {
        "ee": np.concatenate([eef_pos, quat_to_axis_angle(obs["robot0_eef_quat"])]),
        "gripper": np.array(obs["robot0_gripper_qpos"], dtype=np.float64),
        "joint": np.array(obs["robot0_joint_pos"], dtype=np.float64),
    }
