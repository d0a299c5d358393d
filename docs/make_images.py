"""Regenerate the pictures in docs/images: ``uv run python docs/make_images.py``.

For each family, one reset (seed 0) with pixel observations: top row the two views of the start,
bottom row the two views of the goal, upscaled 2x (nearest) so the 128 px images are easy to see.
Push-Tetris (one view): the start beside the goal, rendered at 256 px.
Scene (one view): for each of the five tasks, the start (top) above the goal (bottom), rendered at 256 px.
"""

from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np

import hecrl_envs  # noqa: F401

OUT = Path(__file__).parent / "images"


def start_and_goal(env_id: str, seed: int = 0, quality: str = "fast") -> np.ndarray:
    env = gym.make(env_id, obs_type="pixels", render_quality=quality)
    obs, _ = env.reset(seed=seed)
    rows = [np.concatenate(list(obs[key]), axis=1) for key in ("observation", "goal")]
    return np.concatenate(rows, axis=0).repeat(2, axis=0).repeat(2, axis=1)


def tetris_start_and_goal(env_id: str, seed: int = 0) -> np.ndarray:
    """Push-Tetris (one top view): the start beside the goal, rendered at 256 px."""
    env = gym.make(env_id, obs_type="pixels", image_size=256)
    obs, _ = env.reset(seed=seed)
    gap = np.full((256, 6, 3), 255, dtype=np.uint8)
    return np.concatenate([obs["observation"][0], gap, obs["goal"][0]], axis=1)


def scene_tasks(seed: int = 0) -> np.ndarray:
    """Scene-v0: one column per task (1..5), the start above the goal, rendered at 256 px."""
    env = gym.make("HECRL/Scene-v0", obs_type="pixels", image_size=256)
    columns = []
    for task_id in range(1, 6):
        obs, _ = env.reset(seed=seed, options={"task_id": task_id})
        gap = np.full((6, 256, 3), 255, dtype=np.uint8)
        columns.append(np.concatenate([obs["observation"][0], gap, obs["goal"][0]], axis=0))
        columns.append(np.full((columns[-1].shape[0], 6, 3), 255, dtype=np.uint8))
    return np.concatenate(columns[:-1], axis=1)


if __name__ == "__main__":
    OUT.mkdir(exist_ok=True)
    for env_id, name in [("HECRL/PPP-Cube-3-v0", "ppp-cube-3"), ("HECRL/Stack-Cube-3-v0", "stack-cube-3")]:
        iio.imwrite(OUT / f"{name}.png", start_and_goal(env_id))
    iio.imwrite(OUT / "ppp-cube-3-full-quality.png", start_and_goal("HECRL/PPP-Cube-3-v0", quality="full"))
    for n in (3, 7):
        iio.imwrite(OUT / f"push-tetris-{n}.png", tetris_start_and_goal(f"HECRL/Push-Tetris-{n}-v0"))
    iio.imwrite(OUT / "scene-tasks.png", scene_tasks())
    print(f"wrote {sorted(p.name for p in OUT.glob('*.png'))}")
