"""Markov oracles for the Scene's button, drawer and window (OGBench's scene experts, on our env API).

Each oracle is a small phase machine over the current effector pose and the object's state: reach the
part, operate it, rise, then retreat to a random final pose drawn at ``reset``. Position actions are
``gain * stretch(diff)`` as in ``hecrl_envs.cube.oracles`` (the cube itself uses that module's
``PickPlaceOracle``). Gripper action -1 opens, +1 closes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hecrl_envs.cube.oracles import RetreatingOracle, nearest_symmetric_yaw, oracle_action

BUTTON_MAX_STEPS = 100
BUTTON_ABOVE = np.array([0.0, 0.0, 0.06])
BUTTON_BELOW = np.array([0.0, 0.0, 0.022])
BUTTON_ABOVE_Z = 0.16


class ButtonOracle(RetreatingOracle):
    """Press a button down until its state is the target, then rise and retreat."""

    def act(self, eff: np.ndarray, eff_yaw: float, top: np.ndarray, achieved: bool) -> np.ndarray:
        above_point = top + BUTTON_ABOVE
        if not achieved:
            if np.linalg.norm(above_point[:2] - eff[:2]) > 0.04:  # 1: above the button, gripper closed
                action = oracle_action(above_point - eff, 0.0, 1.0)
            else:  # 2: press
                action = oracle_action(top - BUTTON_BELOW - eff, 0.0, 1.0)
        else:
            yaw_diff = self.final_yaw - eff_yaw
            if eff[2] <= BUTTON_ABOVE_Z:  # 3: release upwards
                rise = np.array([above_point[0], above_point[1], 2 * BUTTON_ABOVE_Z])
                action = oracle_action(rise - eff, yaw_diff, -1.0)
            else:  # 4: retreat
                action = oracle_action(self.final_pos - eff, yaw_diff, -1.0)
            if np.linalg.norm(self.final_pos - eff) <= 0.04:
                self.done = True
        self.steps += 1
        if self.steps >= BUTTON_MAX_STEPS:
            self.done = True
        return action


@dataclass(frozen=True)
class HandleSettings:
    """Constants of a sliding part's oracle."""

    above_offset: float  # approach from this high above the handle
    above_z: float  # "above" once the effector is higher than this; the rise goes to twice it
    drag_gripper: float  # gripper command while dragging (-1 open, +1 closed)
    final_z_min: float  # lowest final-pose height
    max_steps: int = 75


DRAWER = HandleSettings(above_offset=0.12, above_z=0.18, drag_gripper=-1.0, final_z_min=0.0)
WINDOW = HandleSettings(above_offset=0.06, above_z=0.28, drag_gripper=1.0, final_z_min=0.3)


class HandleOracle(RetreatingOracle):
    """Grab a drawer or window handle, drag it until the handle is at its target, rise and retreat."""

    def __init__(self, rng: np.random.Generator, arm_bounds: np.ndarray, settings: HandleSettings):
        bounds = arm_bounds.copy()
        bounds[0, 2] = max(bounds[0, 2], settings.final_z_min)  # the window's final pose stays high
        super().__init__(rng, bounds)
        self.settings = settings

    def act(
        self, eff: np.ndarray, eff_yaw: float, handle: np.ndarray, handle_yaw: float, target: np.ndarray
    ) -> np.ndarray:
        s = self.settings
        grip_yaw = nearest_symmetric_yaw(eff_yaw, handle_yaw, 2) - eff_yaw
        if np.linalg.norm(target - handle) > 0.01:
            if np.linalg.norm(handle[:2] - eff[:2]) > 0.04:  # 1: above the handle
                action = oracle_action(handle + np.array([0.0, 0.0, s.above_offset]) - eff, grip_yaw, -1.0)
            elif np.linalg.norm(handle - eff) > 0.03:  # 2: down to the handle
                action = oracle_action(handle - eff, grip_yaw, -1.0)
            else:  # 3: drag to the target
                action = oracle_action(target - eff, grip_yaw, s.drag_gripper)
        else:
            yaw_diff = self.final_yaw - eff_yaw
            if eff[2] <= s.above_z:  # 4: rise
                rise = np.array([handle[0], handle[1], 2 * s.above_z])
                action = oracle_action(rise - eff, yaw_diff, -1.0)
            else:  # 5: retreat
                action = oracle_action(self.final_pos - eff, yaw_diff, -1.0)
            if np.linalg.norm(self.final_pos - eff) <= 0.04:
                self.done = True
        self.steps += 1
        if self.steps >= s.max_steps:
            self.done = True
        return action
