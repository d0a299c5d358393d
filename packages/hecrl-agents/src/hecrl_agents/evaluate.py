"""Evaluation through Gymnasium, as the paper scores it (``hecrl-eval`` is in ``hecrl_agents.cli.eval``).

Each episode resets with a fixed seed, runs to the step limit (never stopping at the goal) and is
scored by the *last* step's info: ``is_success``, ``success_fraction`` (and ``final_coverage`` where the
env reports it). Also the return and the interaction rate. The first episodes are recorded as mp4:
the env's front view with the goal frame beside it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hecrl_agents.config import ConfigError, EvalConfig, set_key
from hecrl_data.envs import make_env


def evaluate(
    agent,
    env_id: str,
    env_kwargs: dict,
    config: EvalConfig,
    out: Path | None = None,
    encoder: dict | None = None,
    encoder_checkpoint: str | None = None,
) -> dict:
    """Run ``config.episodes`` episodes of ``agent`` and return the averaged final-step metrics.

    ``encoder``: the ``encoder`` entry of a latent dataset's metadata; the pixel env is then wrapped so
    the agent sees latents (``encoder_checkpoint`` overrides the recorded checkpoint path).
    Videos show the front view and the goal frame; for agents with subgoals on envs that can draw them
    (``env.unwrapped.render_subgoal``, the state cube envs) the current subgoal appears as ghost cubes,
    and on encoded envs the decoded subgoal is shown beside the camera image.

    An env may declare how it is evaluated: ``evaluation_env_kwargs`` override the dataset's kwargs (Scene
    data come from random scenes, its evaluation is in task mode), and with ``evaluation_tasks`` episode k
    resets with ``options={"task_id": tasks[k % len(tasks)]}``; the metrics then add ``success_task_<id>``.
    """
    kwargs = dict(env_kwargs)
    if config.max_steps is not None:
        kwargs["max_episode_steps"] = config.max_steps
    env = make_env(env_id, render_mode="rgb_array", **kwargs)
    evaluation_kwargs = getattr(env.unwrapped, "evaluation_env_kwargs", None) or {}
    if any(kwargs.get(key) != value for key, value in evaluation_kwargs.items()):
        env.close()
        env = make_env(env_id, render_mode="rgb_array", **{**kwargs, **evaluation_kwargs})
    tasks = tuple(getattr(env.unwrapped, "evaluation_tasks", None) or ())
    drawer = env.unwrapped
    if encoder is not None:
        from hecrl_agents.encoders.wrapper import encoded_env

        device = str(getattr(getattr(agent, "normalizer", None), "mean", torch.zeros(0)).device)
        env = drawer = encoded_env(env, encoder, checkpoint=encoder_checkpoint, device=device)
    draw_subgoals = hasattr(agent, "current_subgoals") and hasattr(drawer, "render_subgoal")
    per_episode = []
    for k in tqdm(range(config.episodes), desc="evaluating", unit="episode", leave=False):
        record = out is not None and k < config.videos
        options = {"task_id": tasks[k % len(tasks)]} if tasks else None
        obs, info = env.reset(seed=config.seed + k, options=options)
        task_id = info.get("task_id")
        agent.reset_episode()
        goal_frame = info.get("goal_frame")
        frames, subgoal = [], None
        total, moved, steps, generated, fallbacks = 0.0, 0, 0, 0, 0
        while True:
            action = agent.act(obs["observation"][None], obs["goal"][None])[0]
            selection = getattr(agent, "last_selection", None) or {}
            if "fallback" in selection:
                generated += 1
                fallbacks += int(selection["fallback"].sum())
            if record:  # the subgoal the agent acts toward, on the state it acts in
                subgoal = agent.current_subgoals()[0] if draw_subgoals else None
                frames.append(_frame(env, goal_frame, subgoal, drawer))
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            moved += bool(info.get("was_agent_object_interaction", False))
            steps += 1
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
        if "subtask_progress" in info:
            result["subtask_progress"] = float(info["subtask_progress"])
        if tasks:
            result["task_id"] = int(task_id)
        if generated:
            result["subgoal_fallback_rate"] = fallbacks / generated
        per_episode.append(result)
        if record:
            # the final state; an encoded env keeps the last subgoal panel so every frame has one width
            frames.append(_frame(env, goal_frame, subgoal if encoder is not None else None, drawer))
            _write_video(out / f"episode_{k:03d}.mp4", frames, env.metadata.get("render_fps", 20))
    env.close()
    keys = dict.fromkeys(key for r in per_episode for key in r if key != "task_id")
    metrics = {key: float(np.mean([r[key] for r in per_episode if key in r])) for key in keys}
    for task in tasks:
        done = [r["success"] for r in per_episode if r["task_id"] == task]
        if done:
            metrics[f"success_task_{task}"] = float(np.mean(done))
    metrics["episodes"] = len(per_episode)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps({"mean": metrics, "episodes": per_episode}, indent=2))
    return metrics


def _frame(env, goal_frame, subgoal=None, drawer=None) -> np.ndarray:
    drawer = env.unwrapped if drawer is None else drawer
    frame = env.render() if subgoal is None else drawer.render_subgoal(subgoal, views=[0])[0]
    if goal_frame is None:
        return frame
    gap = np.full((frame.shape[0], 4, 3), 255, dtype=np.uint8)
    return np.concatenate([frame, gap, goal_frame], axis=1)


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack(frames), fps=fps, codec="libx264", macro_block_size=1)


VARIANTS = {  # EC-SGIQL test-time ablations (../shared/spec/agents.md 5.2)
    "ours": {"use_filter": True, "disable_subgoals": False},
    "max-value": {"use_filter": False, "disable_subgoals": False},
    "random-sample": {"use_filter": False, "num_samples": 1, "disable_subgoals": False},
    "ec-iql": {"disable_subgoals": True},
}


def apply_overrides(agent, config: EvalConfig, overrides: dict) -> None:
    """EvalConfig keys, and ``sgiql.*`` test-time keys of an EC-SGIQL agent (e.g. sgiql.num_samples=64)."""
    for key, value in overrides.items():
        if key.startswith("sgiql."):
            sgiql = getattr(agent, "sgiql", None)
            if sgiql is None:
                raise ConfigError(
                    f"{key}: the checkpoint's agent ({type(agent).__name__}) has no subgoal settings"
                )
            set_key(sgiql, key.removeprefix("sgiql."), value)
            sgiql.check()
        else:
            set_key(config, key, value)
