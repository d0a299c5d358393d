"""Markov oracles for one cube: pick-and-place and push (the reference's data-collection experts).

An oracle maps the current effector and cube state to an action in [-1, 1]^5. Position actions are
``gain * diff`` where a difference shorter than ``MIN_NORM`` is stretched to that length, so the oracle
almost always asks for the full 5 cm step (the arm then moves about 2 cm per step).
Gripper action -1 opens, +1 closes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_NORM = 0.4
GAIN_POS = 5.0
GAIN_YAW = 3.0
ABOVE_OFFSET = np.array([0.0, 0.0, 0.18])
ABOVE_Z = 0.16  # the effector counts as "above" the table clutter higher than this
PICK_PLACE_MAX_STEPS = 200
PUSH_MAX_STEPS = 100
PUSH_STEPS = 10
PUSH_SIDE_DISTANCE = 0.07
# Approach side of a push, as signs on (cos psi, sin psi). "front"/"back" are the reference's mirror
# images of the block's x axis rather than its perpendicular faces; kept as the data were made this way.
PUSH_FACES = {"right": (1.0, 1.0), "left": (-1.0, -1.0), "front": (-1.0, 1.0), "back": (1.0, -1.0)}


@dataclass
class ArmState:
    """What an oracle sees each step (positions in metres, yaws in radians)."""

    effector_pos: np.ndarray
    effector_yaw: float
    gripper_contact: float
    cube_pos: np.ndarray
    cube_yaw: float


def stretch(diff: np.ndarray) -> np.ndarray:
    """Stretch a difference shorter than MIN_NORM to that length (the oracle never dawdles)."""
    norm = np.linalg.norm(diff)
    return diff if norm >= MIN_NORM else diff / (norm + 1e-6) * MIN_NORM


def nearest_symmetric_yaw(reference: float, yaw: float, order: int) -> float:
    """Among yaw + 2 pi k / order (k = -order..order), the one closest to ``reference``."""
    candidates = yaw + 2 * np.pi * np.arange(-order, order + 1) / order
    return float(candidates[np.argmin(np.abs(reference - candidates))])


def oracle_action(diff: np.ndarray, yaw_diff: float, gripper: float) -> np.ndarray:
    action = np.empty(5)
    action[:3] = stretch(diff) * GAIN_POS
    action[3] = yaw_diff * GAIN_YAW
    action[4] = gripper
    return np.clip(action, -1.0, 1.0)


class RetreatingOracle:
    """An oracle that ends by retreating to a random final pose, drawn (in ``arm_bounds``) at reset."""

    def __init__(self, rng: np.random.Generator, arm_bounds: np.ndarray):
        self.rng = rng
        self.arm_bounds = arm_bounds
        self.done = True

    def reset(self) -> None:
        self.done = False
        self.steps = 0
        self.final_pos = self.rng.uniform(self.arm_bounds[0], self.arm_bounds[1])
        self.final_yaw = self.rng.uniform(-np.pi, np.pi)


class PickPlaceOracle(RetreatingOracle):
    """Grasp the cube, carry it above its target, put it down, release, retreat to a random final pose."""

    def act(self, s: ArmState, target_pos: np.ndarray, target_yaw: float) -> np.ndarray:
        eff = s.effector_pos
        cube_yaw = nearest_symmetric_yaw(s.effector_yaw, s.cube_yaw, 4)
        goal_yaw = nearest_symmetric_yaw(s.effector_yaw, target_yaw, 4)
        closed, opened = s.gripper_contact > 0.5, s.gripper_contact < 0.1
        above = eff[2] > ABOVE_Z
        over_cube = np.linalg.norm(s.cube_pos[:2] - eff[:2]) <= 0.04
        at_cube = np.linalg.norm(s.cube_pos - eff) <= 0.02
        over_target = np.linalg.norm(target_pos[:2] - s.cube_pos[:2]) <= 0.04
        at_target = np.linalg.norm(target_pos - s.cube_pos) <= 0.02

        if not at_target:
            if not over_cube:  # 1: above the cube
                action = oracle_action(s.cube_pos + ABOVE_OFFSET - eff, cube_yaw - s.effector_yaw, -1.0)
            elif not at_cube:  # 2: down to the cube
                action = oracle_action(s.cube_pos - eff, cube_yaw - s.effector_yaw, -1.0)
            elif not closed:  # 3: grasp
                action = oracle_action(s.cube_pos - eff, cube_yaw - s.effector_yaw, 1.0)
            elif not above and not over_target:  # 4: lift
                lift = np.array([s.cube_pos[0], s.cube_pos[1], 2 * ABOVE_OFFSET[2]])
                action = oracle_action(lift - eff, goal_yaw - cube_yaw, 1.0)
            elif not over_target:  # 5: carry above the target
                action = oracle_action(target_pos + ABOVE_OFFSET - eff, goal_yaw - cube_yaw, 1.0)
            else:  # 6: lower onto the target
                action = oracle_action(target_pos - eff, goal_yaw - cube_yaw, 1.0)
        else:
            if not opened:  # 7: release
                action = oracle_action(target_pos - eff, goal_yaw - cube_yaw, -1.0)
            elif not above:  # 8: rise
                rise = np.array([s.cube_pos[0], s.cube_pos[1], 2 * ABOVE_Z])
                action = oracle_action(rise - eff, self.final_yaw - s.effector_yaw, -1.0)
            else:  # 9: retreat to the final pose
                action = oracle_action(self.final_pos - eff, self.final_yaw - s.effector_yaw, -1.0)
            if np.linalg.norm(self.final_pos - eff) <= 0.04:
                self.done = True
        self.steps += 1
        if self.steps >= PICK_PLACE_MAX_STEPS:
            self.done = True
        return action


class PushOracle:
    """Go down beside the cube on a random side, then shove it toward its centre for 10 steps.

    The push ignores the target position (as in the reference): it produces short, varied displacements.
    """

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.done = True

    def reset(self) -> None:
        self.done = False
        self.steps = 0
        self.push_steps = 0
        self.pushing = False
        self.face = PUSH_FACES[("right", "left", "front", "back")[self.rng.integers(4)]]

    def act(
        self, s: ArmState, target_pos: np.ndarray | None = None, target_yaw: float | None = None
    ) -> np.ndarray:
        eff = s.effector_pos
        psi = nearest_symmetric_yaw(s.effector_yaw, s.cube_yaw, 4)
        side = s.cube_pos + PUSH_SIDE_DISTANCE * np.array(
            [self.face[0] * np.cos(psi), self.face[1] * np.sin(psi), 0]
        )
        yaw_diff = psi - s.effector_yaw
        if not self.pushing and np.linalg.norm(side[:2] - eff[:2]) > 0.04:  # 1: above the side point
            action = oracle_action(side + ABOVE_OFFSET - eff, yaw_diff, -1.0)
        elif not self.pushing and np.linalg.norm(side - eff) > 0.02:  # 2: down beside the cube
            action = oracle_action(side - eff, yaw_diff, 1.0)
        else:  # 3: push toward the cube's centre
            self.pushing = True
            action = oracle_action(s.cube_pos - eff, yaw_diff, 1.0)
            self.push_steps += 1
        self.steps += 1
        if self.steps >= PUSH_MAX_STEPS or self.push_steps >= PUSH_STEPS:
            self.done = True
        return action
