"""The LIBERO evaluation protocol of docs/DESIGN.md, every constant in one place.

The evaluator and the demo recorder both read these, so a recorded demonstration starts from exactly the
state a policy is evaluated from.
"""

from __future__ import annotations

# Max policy steps per episode (settle steps not counted), as in LIBERO's and OpenVLA's evaluation scripts.
MAX_POLICY_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
SUITES = tuple(MAX_POLICY_STEPS)

INIT_STATES_PER_TASK = 50  # one evaluation episode per init state
ENV_SEED = 0  # env.seed() before every reset

# Before the policy acts, the scene settles (objects drop onto the table) with the gripper held open.
SETTLE_STEPS = 10
SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)

# Cameras: robosuite names of the two views the policy sees.
CAMERAS = {"primary": "agentview", "wrist": "robot0_eye_in_hand"}
CAMERA_SIZE = 128  # square frames, as in the released LIBERO data
IMAGE_CONVENTION = "opengl"  # raw frames are upside down, as robosuite renders them and LIBERO stores them

# Action: delta eef position (3), delta rotation (3), gripper (-1 open, +1 close); OSC_POSE controller.
CONTROLLER = "OSC_POSE"
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0

# Receding horizon control with temporal ensembling over the policy's chunks (of its own horizon H).
EXECUTED_ACTIONS = 3  # actions executed before replanning
ENSEMBLE_K = 0.01  # weights exp(-k * i), i = 0 the oldest prediction for that step
