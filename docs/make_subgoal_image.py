"""Picture the first subgoal an EC-SGIQL checkpoint chooses, on a few random (start, goal) pairs.

    uv run python docs/make_subgoal_image.py --checkpoint runs/ppp3-ecsgiql/checkpoints/best.pt

Each row: the start with the chosen subgoal drawn as ghost cubes (front view), then the goal. Written
to docs/images/subgoals.png (or --out).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from hecrl_agents.train import load_agent
from hecrl_data.envs import make_env


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--seeds", default="0,1,2", help="env reset seeds, one row each")
    parser.add_argument("--size", type=int, default=256, help="rendered image size")
    parser.add_argument("--out", default=str(Path(__file__).parent / "images" / "subgoals.png"))
    args = parser.parse_args()
    agent, checkpoint = load_agent(args.checkpoint)
    kwargs = {**checkpoint["env_kwargs"], "image_size": args.size}
    env = make_env(checkpoint["env_id"], render_mode="rgb_array", **kwargs)
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        obs, info = env.reset(seed=seed)
        agent.reset_episode()
        with torch.no_grad():
            agent.act(obs["observation"][None], obs["goal"][None])
        start = env.unwrapped.render_subgoal(agent.current_subgoals()[0], views=[0])[0]
        gap = np.full((start.shape[0], 6, 3), 255, dtype=np.uint8)
        rows.append(np.concatenate([start, gap, info["goal_frame"]], axis=1))
    env.close()
    separator = np.full((6, rows[0].shape[1], 3), 255, dtype=np.uint8)
    picture = np.concatenate([part for row in rows for part in (row, separator)][:-1], axis=0)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(args.out, picture)
    print(f"wrote {args.out} ({picture.shape[1]} x {picture.shape[0]})")


if __name__ == "__main__":
    main()
