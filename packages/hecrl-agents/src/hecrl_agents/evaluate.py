"""Evaluation through Gymnasium, as the paper scores it, and ``hecrl-eval``.

Each episode resets with a fixed seed, runs to the step limit (never stopping at the goal) and is
scored by the *last* step's info: ``is_success``, ``success_fraction`` (and ``final_coverage`` where the
env reports it). Also the return and the interaction rate. The first episodes are recorded as mp4:
the env's front view with the goal frame beside it.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hecrl_agents.config import ConfigError, EvalConfig, parse_overrides, set_key
from hecrl_data.envs import make_env


def evaluate(agent, env_id: str, env_kwargs: dict, config: EvalConfig, out: Path | None = None) -> dict:
    """Run ``config.episodes`` episodes of ``agent`` and return the averaged final-step metrics."""
    kwargs = dict(env_kwargs)
    if config.max_steps is not None:
        kwargs["max_episode_steps"] = config.max_steps
    env = make_env(env_id, render_mode="rgb_array", **kwargs)
    per_episode = []
    for k in tqdm(range(config.episodes), desc="evaluating", unit="episode", leave=False):
        record = out is not None and k < config.videos
        obs, info = env.reset(seed=config.seed + k)
        agent.reset_episode()
        goal_frame = info.get("goal_frame")
        frames = [_frame(env, goal_frame)] if record else []
        total, moved, steps = 0.0, 0, 0
        while True:
            action = agent.act(obs["observation"][None], obs["goal"][None])[0]
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            moved += bool(info.get("was_agent_object_interaction", False))
            steps += 1
            if record:
                frames.append(_frame(env, goal_frame))
            if terminated or truncated:
                break
        result = {
            "success": float(info.get("is_success", 0.0)),
            "success_fraction": float(info.get("success_fraction", 0.0)),
            "return": total,
            "interaction_rate": moved / steps,
            "steps": steps,
        }
        if "final_coverage" in info:
            result["final_coverage"] = float(info["final_coverage"])
        per_episode.append(result)
        if record:
            _write_video(out / f"episode_{k:03d}.mp4", frames, env.metadata.get("render_fps", 20))
    env.close()
    metrics = {key: float(np.mean([r[key] for r in per_episode])) for key in per_episode[0]}
    metrics["episodes"] = len(per_episode)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps({"mean": metrics, "episodes": per_episode}, indent=2))
    return metrics


def _frame(env, goal_frame) -> np.ndarray:
    frame = env.render()
    if goal_frame is None:
        return frame
    gap = np.full((frame.shape[0], 4, 3), 255, dtype=np.uint8)
    return np.concatenate([frame, gap, goal_frame], axis=1)


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack(frames), fps=fps, codec="libx264", macro_block_size=1)


def main(argv: list[str] | None = None) -> None:
    """hecrl-eval --checkpoint FILE [--out DIR] [key=value ...] (keys of EvalConfig, e.g. episodes=100)."""
    import argparse

    from hecrl_agents.train import load_agent

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--checkpoint", required=True, help="a latest.pt or best.pt written by hecrl-train")
    parser.add_argument(
        "--out", default=None, help="where metrics.json and videos go (default: beside the checkpoint)"
    )
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument(
        "overrides", nargs="*", help="EvalConfig keys, e.g. episodes=100 max_steps=1000 videos=3"
    )
    args = parser.parse_args(argv)
    try:
        agent, checkpoint = load_agent(args.checkpoint, args.device)
        config = EvalConfig(**checkpoint["config"]["eval"])
        for key, value in parse_overrides(args.overrides).items():
            set_key(config, key, value)
    except (ConfigError, FileNotFoundError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    env_id = config.env_id or checkpoint["env_id"]
    out = (
        Path(args.out)
        if args.out
        else Path(args.checkpoint).parent.parent / "eval" / Path(args.checkpoint).stem
    )
    with torch.no_grad():
        metrics = evaluate(agent, env_id, checkpoint["env_kwargs"], config, out)
    print(json.dumps({"env_id": env_id, "eval": asdict(config), "metrics": metrics}, indent=2))
    print(f"wrote {out / 'metrics.json'} and {min(config.videos, config.episodes)} video(s) in {out}")


if __name__ == "__main__":
    main()
