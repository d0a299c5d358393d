"""Tiny numpy envs for the evaluation tests (importable by env workers as ``evalenvs:ID``)."""

import os

import gymnasium as gym
import numpy as np


class BreakingEnv(gym.Env):
    """Entity observations (2, 13) that never change; the episode reset with ``break_seed`` fails at step
    ``break_step``: by raising (``how="raise"``) or by its process dying (``how="exit"``)."""

    metadata = {"render_modes": [], "render_fps": 20}

    def __init__(self, break_seed: int = 10_002, break_step: int = 7, how: str = "raise"):
        box = gym.spaces.Box(-np.inf, np.inf, shape=(2, 13), dtype=np.float32)
        self.observation_space = gym.spaces.Dict({"observation": box, "goal": box})
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float32)
        self.break_seed, self.break_step, self.how = break_seed, break_step, how
        self._seed, self._t = None, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._seed, self._t = seed, 0
        return self._obs(), {"is_success": False}

    def step(self, action):
        if self._seed == self.break_seed and self._t == self.break_step:
            if self.how == "exit":
                os._exit(3)
            raise RuntimeError("the env broke")
        self._t += 1
        return self._obs(), -1.0, False, False, {"is_success": False, "success_fraction": 0.0}

    def _obs(self):
        frame = np.zeros((2, 13), np.float32)
        return {"observation": frame, "goal": frame.copy()}


gym.register("Test/Breaking-v0", entry_point=BreakingEnv, max_episode_steps=20)
