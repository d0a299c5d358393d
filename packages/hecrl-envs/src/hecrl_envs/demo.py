"""A scripted rollout that shows an environment working: ``hecrl-envs-demo``.

Runs the env's scripted data-collection policy for one episode with pixel observations and writes,
into ``--out``:

- ``rollout.mp4``: the two camera views side by side, one frame per step;
- ``views.png``: top row the first observation's views, bottom row the goal's views;
- ``summary.json``: the env ID, seed, steps, final success and how far each cube moved.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
from tqdm import tqdm

import hecrl_envs  # noqa: F401  (registers the IDs)


def tile(views: np.ndarray) -> np.ndarray:
    """(V, H, W, 3) -> (H, V * W, 3)."""
    return np.concatenate(list(views), axis=1)


def run(env_id: str, seed: int, steps: int, out: Path) -> dict:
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env-id", default="HECRL/PPP-Cube-3-v0", help="any HECRL ID")
    parser.add_argument("--seed", type=int, default=0, help="seeds the env and the scripted policy")
    parser.add_argument(
        "--steps", type=int, default=200, help="steps to roll out (the episode limit caps it)"
    )
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="folder for the video and images")
    args = parser.parse_args(argv)
    if args.env_id not in hecrl_envs.ENV_IDS:
        parser.error(f"--env-id {args.env_id!r} is not one of {', '.join(hecrl_envs.ENV_IDS)}")
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    summary = run(args.env_id, args.seed, args.steps, args.out)
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out / 'rollout.mp4'}, {args.out / 'views.png'} and {args.out / 'summary.json'}")


if __name__ == "__main__":
    main()
