"""A scripted pick-and-place expert that reads privileged object poses from the simulator.

Proportional position control, orientation held, gripper pointing down (the Panda's fingers then close along
world y, so a bowl is grasped at its rim, one finger inside, one outside). Phases: hover above the grasp point,
descend, close, lift, carry the object over the target, lower it, release.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator.protocol import GRIPPER_CLOSE, GRIPPER_OPEN

GAIN = 10.0  # a[:3] = clip(GAIN * (target - eef), -max_speed, max_speed); OSC_POSE maps 1 to 5 cm per step
PHASES = ("hover", "descend", "close", "lift", "carry", "lower", "release")


@dataclass(frozen=True)
class GraspPlan:
    """Where to grasp, relative to the object's origin; the rest of the motion follows from the poses."""

    grasp_offset_y: float = 0.045  # rim offset along world y, m (the bowl's wall is ~4.7 cm from its centre)
    grasp_height: float = 0.03  # grip site above the object's origin at the grasp, m
    hover_height: float = 0.12  # above the grasp point before descending, and carry height above the target
    place_height: float = 0.01  # object origin above the target's origin when released (a bowl rests at ~0.007)
    close_steps: int = 15
    tolerance: float = 0.01  # m; a reaching phase ends within this distance of its target
    max_phase_steps: int = 60  # a reaching phase that has not converged by then moves on anyway
    # Half the controller's range (2.5 cm per step): with 3 actions executed per replan, a policy imitating a
    # full-speed expert would commit to 15 cm of motion between observations, too much to correct in time.
    max_speed: float = 0.5


class PickPlaceExpert:
    """Closed-loop expert for "pick up <obj> and place it on <target>" (a BDDL goal On(obj, target)); the target
    is an object or a fixture's region (a site such as the stove's cook region or the cabinet's top side), whose
    position the caller reads from the simulator at every step."""

    def __init__(self, pick_object: str, place_target: str, plan: GraspPlan = GraspPlan()):
        self.pick_object, self.place_target, self.plan = pick_object, place_target, plan
        self.phase_index, self.phase_steps = 0, 0
        self.grasp_z: float | None = None  # object height when the lift starts

    @property
    def phase(self) -> str:
        return PHASES[self.phase_index]

    def act(self, obs: dict, target: np.ndarray) -> np.ndarray:
        """The action (7,) from observation `obs` with the place target at world position `target` (3,)."""
        eef = obs["robot0_eef_pos"]
        obj = obs[f"{self.pick_object}_pos"]
        p = self.plan
        grasp_point = obj + np.array([0.0, p.grasp_offset_y, p.grasp_height])
        # Once grasped, move the eef so that the object (not the eef) ends up over the target.
        object_to_target = target - obj
        phase = self.phase
        if phase == "hover":
            goal, gripper = grasp_point + [0, 0, p.hover_height], GRIPPER_OPEN
        elif phase == "descend":
            goal, gripper = grasp_point, GRIPPER_OPEN
        elif phase == "close":
            goal, gripper = eef, GRIPPER_CLOSE
        elif phase == "lift":
            goal, gripper = np.array([eef[0], eef[1], self._carry_height(obj, target)]), GRIPPER_CLOSE
        elif phase == "carry":
            goal = eef + [object_to_target[0], object_to_target[1], 0.0]
            goal[2] = self._carry_height(obj, target)
            gripper = GRIPPER_CLOSE
        elif phase == "lower":
            goal, gripper = eef + object_to_target + [0, 0, p.place_height], GRIPPER_CLOSE
        else:  # release
            goal, gripper = eef, GRIPPER_OPEN
        action = np.zeros(7)
        action[:3] = np.clip(GAIN * (goal - eef), -p.max_speed, p.max_speed)
        action[6] = gripper
        # Lowering ends on height alone: the plate's contact leaves a small horizontal error the arm can't close.
        error = goal - eef
        self._advance(abs(error[2]) if phase == "lower" else float(np.linalg.norm(error)))
        return action

    def _carry_height(self, obj: np.ndarray, target: np.ndarray) -> float:
        """Eef height while carrying: hover height above the higher of where the object was grasped and the target."""
        if self.grasp_z is None:
            self.grasp_z = float(obj[2])
        return max(self.grasp_z, float(target[2])) + self.plan.hover_height + self.plan.grasp_height

    def _advance(self, distance: float) -> None:
        self.phase_steps += 1
        p = self.plan
        if self.phase == "close":
            done = self.phase_steps >= p.close_steps
        elif self.phase == "release":
            done = False  # the episode ends when the environment reports success
        else:
            done = distance < p.tolerance or self.phase_steps >= p.max_phase_steps
        if done:
            self.phase_index, self.phase_steps = self.phase_index + 1, 0
