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


def env_seed(init_index: int) -> int:
    """The env.seed() before the reset of init state `init_index`. A LIBERO init state holds the movable objects
    and the robot, not the fixtures (cabinet, stove, rack: bodies placed in the model), which every reset samples
    anew from numpy's global RNG, up to 2 cm and a few degrees apart: the seed decides where they stand, and a
    recorded demonstration and its evaluation stand in one layout only if they share it. One seed per init state
    gives every episode a layout of its own, as the field's seed-once-per-task scripts do, and the same one in
    whichever environment, order or resumed run it is played; it is LeRobot's rule (episode k seeded `--seed` + k,
    so `lerobot-eval --seed=0` plays init state k in this layout)."""
    return init_index


ENV_SEEDS = "init index"  # env_seed's rule, as results and recordings name it: runs under another rule never mix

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
