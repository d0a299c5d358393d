"""A scripted rollout that shows an environment working (``hecrl-envs-demo``, in ``hecrl_envs.cli.demo``).

Runs the env's scripted data-collection policy for one episode with pixel observations and writes,
into ``out``:

- ``rollout.mp4``: the two camera views side by side, one frame per step;
- ``views.png``: top row the first observation's views, bottom row the goal's views;
- ``summary.json``: the env ID, seed, steps, final success and how far each cube moved.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
from tqdm import tqdm

import hecrl_envs  # registers the IDs


@dataclass
class DemoConfig:
    """Record one episode of an environment's scripted collection policy on pixel observations."""

    env_id: str = "HECRL/PPP-Cube-3-v0"
    """Any HECRL ID (hecrl_envs.ENV_IDS)."""
    seed: int = 0
    """Seeds the env and the scripted policy."""
    steps: int = 200
    """Steps to roll out (the episode limit caps it)."""
    out: Path = Path("runs/demo")
    """Folder for rollout.mp4, views.png and summary.json."""


def tile(views: np.ndarray) -> np.ndarray:
    """(V, H, W, 3) -> (H, V * W, 3)."""
    return np.concatenate(list(views), axis=1)


def run(config: DemoConfig) -> dict:
    """Roll out ``config.steps`` scripted steps and write the video, the views and the summary."""
    env_id, seed, steps, out = config.env_id, config.seed, config.steps, Path(config.out)
    if env_id not in hecrl_envs.ENV_IDS:
        raise ValueError(f"env_id {env_id!r} is not one of {', '.join(hecrl_envs.ENV_IDS)}")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    env = gym.make(env_id, obs_type="pixels")
    collection_kwargs = getattr(env.unwrapped, "collection_env_kwargs", None)
    if collection_kwargs:  # e.g. Scene: random scenes, as hecrl-collect makes them
        env.close()
        env = gym.make(env_id, obs_type="pixels", **collection_kwargs)
    env_seed, policy_seed = np.random.SeedSequence(seed).generate_state(2)  # two independent streams
    policy = env.unwrapped.scripted_policy(int(policy_seed))
    obs, info = env.reset(seed=int(env_seed))
    policy.reset()
    start = env.unwrapped.cube_positions
    out.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out / "views.png", np.concatenate([tile(obs["observation"]), tile(obs["goal"])], axis=0))

    frames = [tile(obs["observation"])]
    lifted = 0.0
    for _ in tqdm(range(steps), desc=f"{env_id} scripted rollout", unit="step"):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        frames.append(tile(obs["observation"]))
        lifted = max(lifted, float(env.unwrapped.cube_positions[:, 2].max()))
        if terminated or truncated:
            break
    fps = env.metadata["render_fps"]
    iio.imwrite(out / "rollout.mp4", np.stack(frames), fps=fps, codec="libx264", macro_block_size=1)
    summary = {
        "env_id": env_id,
        "seed": seed,
        "steps": len(frames) - 1,
        "is_success": info["is_success"],
        "success_fraction": info["success_fraction"],
        "cube_displacement_m": np.linalg.norm(env.unwrapped.cube_positions - start, axis=1).round(4).tolist(),
        "highest_cube_z_m": round(lifted, 4),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    env.close()
    return summary
