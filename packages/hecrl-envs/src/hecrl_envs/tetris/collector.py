"""Push-Tetris data collection: the reference's "constrained random" pusher.

Each step draws a ~ U(-1, 1)^2, takes the target position + 100 a, clips it per axis to a box of
+-``box`` px around the current target block's position and converts back to an action. Far from the
block the pusher is drawn toward it; near it, it random-walks and pushes. The target block is redrawn
every ``retarget_every`` steps. All randomness comes from the policy's own generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hecrl_envs.tetris.world import ACTION_SCALE


@dataclass
class ConstrainedRandomSettings:
    """Settings of the constrained-random collector (defaults: the reference's); recorded in datasets."""

    box: float = 100.0
    """Half-width (px) of the box around the target block that the pusher's target is clipped to."""
    retarget_every: int = 100
    """Steps between redraws of the target block."""

    def __post_init__(self):
        if self.box <= 0 or self.retarget_every < 1:
            raise ValueError(f"box={self.box} must be > 0 and retarget_every={self.retarget_every} >= 1")


class ConstrainedRandomPolicy:
    """Callable obs -> action; ``reset()`` at every episode start (the env's reset comes first)."""

    episode_length = 400  # the reference's Push-Tetris datasets: 2500 episodes x 400 steps

    def __init__(self, env, rng=None, **settings):
        self.env = env.unwrapped
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.settings = ConstrainedRandomSettings(**settings)
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.target = int(self.rng.integers(self.env.num_objects))

    def __call__(self, obs=None) -> np.ndarray:
        if self.steps and self.steps % self.settings.retarget_every == 0:
            self.target = int(self.rng.integers(self.env.num_objects))
        self.steps += 1
        agent = self.env.agent_position
        block = self.env.block_poses[self.target, :2]
        proposal = agent + ACTION_SCALE * self.rng.uniform(-1.0, 1.0, 2)
        box = self.settings.box
        target = np.clip(proposal, block - box, block + box)
        return np.clip((target - agent) / ACTION_SCALE, -1.0, 1.0).astype(np.float32)
