"""Evaluation through Gymnasium, as the paper scores it, over a vector of envs (``hecrl-eval`` is in
``hecrl_agents.cli.eval``).

Episode k resets with seed ``eval.seed + k`` (Scene: task 1 + k % 5), runs to the step limit (never
stopping at the goal) and is scored by the *last* step's info: ``is_success``, ``success_fraction`` (and
``final_coverage`` or ``subtask_progress`` where the env reports them), plus the return and the
interaction rate. The episodes run in ``eval.num_envs`` env worker processes (Gymnasium's
``AsyncVectorEnv``, ``hecrl_agents.episodes``); every step makes one batched policy call for all live
envs, and every per-episode random stream of the agent is seeded by the episode number, so the results do
not depend on ``num_envs``. The first ``eval.videos`` episodes are recorded by the workers that run them:
the front view at ``eval.video_size`` px with the agent's current subgoal (ghost cubes, or the decoded
subgoal of an image agent beside it) and the goal frame.
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from hecrl_agents.acting import num_subgoals, subgoal_budget
from hecrl_agents.config import ConfigError, EvalConfig, set_key
from hecrl_agents.episodes import EpisodeVector, cpu_count, env_creator
from hecrl_agents.iql import TEST_TIME_IQL
from hecrl_data.eval_envs import EpisodePlan

ID_KEYS = ("episode", "seed", "task_id")  # per-episode entries that are not averaged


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

    ``encoder``: the ``encoder`` entry of a latent dataset's metadata; the pixel envs' images are then
    encoded in the policy process, every live env's in one call per step (``encoder_checkpoint``
    overrides the recorded checkpoint path).

    An env may declare how it is evaluated: ``evaluation_env_kwargs`` override the dataset's kwargs (Scene
    data come from random scenes, its evaluation is in task mode), and with ``evaluation_tasks`` episode k
    resets with ``options={"task_id": tasks[k % len(tasks)]}``; the metrics then add ``success_task_<id>``.
    ``metrics.json`` (in ``out``) holds the means, every episode's numbers, and the wall time.
    """
    started = time.perf_counter()
    if config.episodes < 1:
        raise ConfigError(f"eval.episodes={config.episodes}: evaluate at least one episode")
    kwargs, tasks = evaluation_env(env_id, env_kwargs, config.max_steps)
    num_envs = resolve_num_envs(config.num_envs, config.episodes)
    recorders = min(config.videos, num_envs) if out is not None else 0
    plan = EpisodePlan(
        seed=config.seed,
        tasks=tasks,
        redraw_solved=config.redraw_solved,
        video_dir=str(out) if recorders else None,
        videos=config.videos if recorders else 0,
    )
    vector = EpisodeVector(
        env_id,
        kwargs,
        plan,
        num_envs,
        recorders,
        config.video_size,
        config.start_method,
        config.worker_timeout,
    )
    limit = episode_limit(env_id, kwargs)
    with vector, policy_threads(config.policy_threads), subgoals_for_episode_limit(agent, limit) as budget:
        policy = VectorPolicy(agent, vector, encoder, encoder_checkpoint)
        per_episode = run_episodes(vector, policy, config.episodes)
    seconds = time.perf_counter() - started
    metrics = summarise(per_episode, tasks)
    metrics.update(num_envs=num_envs, eval_seconds=seconds, episodes_per_second=len(per_episode) / seconds)
    if budget is not None:
        metrics["num_subgoals"] = budget
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps({"mean": metrics, "episodes": per_episode}, indent=2))
    return metrics


def episode_limit(env_id: str, kwargs: dict) -> int | None:
    """The evaluation episodes' step limit: ``max_episode_steps`` in the kwargs, else the registered one."""
    if kwargs.get("max_episode_steps"):
        return int(kwargs["max_episode_steps"])
    env_creator(env_id)  # registers a ``module:ID`` env
    return gym.spec(env_id.rpartition(":")[2]).max_episode_steps


def subgoal_schedule(agent):
    """(settings, interval key) of an agent that acts toward subgoals on a schedule (HIQL, EC-SGIQL)."""
    if hasattr(agent, "sgiql"):
        return agent.sgiql, "subgoal_interval"
    if hasattr(agent, "goal_actor"):
        return agent.config, "subgoal_steps"
    return None, None


@contextmanager
def subgoals_for_episode_limit(agent, limit: int | None):
    """Yields the subgoal budget the evaluation acts with (None: the agent has no subgoals). A budget the
    agent's settings leave open (``num_subgoals`` None) is set from the episode limit for the evaluation
    (hecrl_agents.acting.subgoal_budget: the last 100-200 steps head for the goal, as the reference's)."""
    settings, interval = subgoal_schedule(agent)
    if settings is None:
        yield None
        return
    if getattr(settings, "disable_subgoals", False):  # EC-SGIQL acting as EC-IQL: toward the goal only
        yield 0
        return
    if settings.num_subgoals is not None or limit is None:
        yield num_subgoals(settings.num_subgoals)
        return
    settings.num_subgoals = subgoal_budget(limit, getattr(settings, interval))
    try:
        yield settings.num_subgoals
    finally:
        settings.num_subgoals = None


def evaluation_env(env_id: str, env_kwargs: dict, max_steps: int | None) -> tuple[dict, tuple[int, ...]]:
    """The kwargs the evaluation envs are made with, and the env's evaluation tasks (if it has any)."""
    kwargs = dict(env_kwargs)
    if max_steps is not None:
        kwargs["max_episode_steps"] = max_steps
    creator = env_creator(env_id)
    kwargs.update(getattr(creator, "evaluation_env_kwargs", None) or {})
    return kwargs, tuple(getattr(creator, "evaluation_tasks", None) or ())


def resolve_num_envs(num_envs: int | None, episodes: int) -> int:
    """``eval.num_envs`` (None: the CPU cores), at most ``episodes``."""
    if num_envs is not None and num_envs < 1:
        raise ConfigError(f"eval.num_envs={num_envs}: give at least 1 env worker (or None: one per core)")
    return max(1, min(num_envs or cpu_count(), episodes))


@contextmanager
def policy_threads(threads: int | None):
    """Torch's intra-op threads set to ``threads`` for the block (None: unchanged)."""
    if threads is None:
        yield
        return
    if threads < 1:
        raise ConfigError(f"eval.policy_threads={threads}: give at least 1 thread (or None)")
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_episodes(vector: EpisodeVector, policy: VectorPolicy, episodes: int) -> list[dict]:
    """Episodes 0..episodes-1 on the vector's workers: each worker takes the next episode when its own
    ends; every step one batched policy call for the live workers. Returns one result per episode."""
    pending = iter(range(episodes))
    results: dict[int, dict] = {}
    starts = {}
    space = vector.single_action_space
    obs = start_episodes(vector, policy, {w: next(pending) for w in range(vector.num_envs)}, starts)
    with tqdm(total=episodes, desc="evaluating", unit="episode", leave=False) as bar:
        while vector.live.any():
            rows = np.flatnonzero(vector.live)
            actions = np.zeros((vector.num_envs, *space.shape), dtype=space.dtype)
            actions[rows] = policy.act(obs, rows)
            recorded = vector.live & (vector.episodes < vector.plan.videos)
            if recorded.any():
                vector.set_overlay(
                    [policy.overlay(w) if recorded[w] else None for w in range(vector.num_envs)]
                )
            episode_of = vector.episodes.copy()
            obs, finished = vector.step(actions)
            for worker, result in finished.items():
                k = int(episode_of[worker])
                seed, at_reset = starts.pop(k)
                results[k] = {
                    "episode": k,
                    "seed": seed,
                    **tidy(result),
                    **at_reset,
                    **policy.episode_stats(worker),
                }
            if finished:  # not every step: a bar in a log file would write a line per 0.1 s
                bar.update(len(finished))
            following = {w: e for w in finished if (e := next(pending, None)) is not None}
            if following:
                obs = start_episodes(vector, policy, following, starts)
    return [results[k] for k in range(episodes)]


def start_episodes(vector: EpisodeVector, policy: VectorPolicy, assignment: dict, starts: dict) -> dict:
    """Start ``assignment`` {worker: episode}; note each episode's seed and what held at its reset
    (the goal already, and how often it was redrawn) in ``starts``."""
    obs, infos = vector.start(assignment)
    rows = np.array(list(assignment))
    policy.begin(rows, np.array(list(assignment.values())), obs)
    for worker, episode in assignment.items():
        at_reset = {"solved_at_reset": float(infos["solved_at_reset"][worker])}
        if vector.plan.redraw_solved:
            at_reset["redraws"] = int(infos["redraws"][worker])
        starts[episode] = (int(infos["episode_seed"][worker]), at_reset)
    return obs


def tidy(result: dict) -> dict:
    """Integers where the quantity is one (the workers send floats)."""
    return {k: int(v) if k in ("steps", "task_id") else v for k, v in result.items()}


def summarise(per_episode: list[dict], tasks: tuple[int, ...]) -> dict:
    """Means over episodes of every per-episode number (and per task where the env has tasks)."""
    keys = dict.fromkeys(key for r in per_episode for key in r if key not in ID_KEYS)
    metrics = {key: float(np.mean([r[key] for r in per_episode if key in r])) for key in keys}
    for task in tasks:
        done = [r["success"] for r in per_episode if r.get("task_id") == task]
        if done:
            metrics[f"success_task_{task}"] = float(np.mean(done))
    metrics["episodes"] = len(per_episode)
    return metrics


class VectorPolicy:
    """The agent as the evaluation loop drives it: per step one batched ``act`` for the live env rows
    (``act(observation, goal, rows=...)``, whose episode state is per row), the camera images of image
    agents encoded in one call, and what each recorded episode's video shows of the agent's subgoal."""

    def __init__(
        self, agent, vector: EpisodeVector, encoder: dict | None = None, checkpoint: str | None = None
    ):
        self.agent = agent
        self.encoder = None
        if encoder is not None:
            from hecrl_agents.encoders.wrapper import BatchEncoder, frozen_encoder

            device = str(getattr(getattr(agent, "normalizer", None), "mean", torch.zeros(0)).device)
            frozen = frozen_encoder(encoder, checkpoint=checkpoint, device=device)
            self.encoder = BatchEncoder(frozen, vector.num_envs, vector.envs.single_observation_space)
        self.draws_subgoals = hasattr(agent, "current_subgoals")
        self._generated = np.zeros(vector.num_envs, dtype=np.int64)  # subgoal selections per env row
        self._fallbacks = np.zeros(vector.num_envs, dtype=np.int64)  # ... that fell back to the goal
        self._subgoals = None

    def begin(self, rows: np.ndarray, episodes: np.ndarray, obs: dict) -> None:
        self.agent.reset_episode(rows, episodes)
        self._generated[rows] = 0
        self._fallbacks[rows] = 0
        if self.encoder is not None:
            self.encoder.begin(rows, obs["goal"][rows])

    def act(self, obs: dict, rows: np.ndarray) -> np.ndarray:
        if self.encoder is not None:
            observation, goal = self.encoder.encode(obs["observation"][rows], rows)
        else:
            observation, goal = obs["observation"][rows], obs["goal"][rows]
        actions = self.agent.act(observation, goal, rows=rows)
        selection = getattr(self.agent, "last_selection", None) or {}
        if "fallback" in selection:
            self._generated[selection["rows"]] += 1
            self._fallbacks[selection["rows"]] += selection["fallback"].cpu().numpy().astype(np.int64)
        self._subgoals = None
        return actions

    def overlay(self, row: int) -> dict | None:
        """What env ``row``'s next video frame shows of the subgoal: ghosts, a decoded picture or nothing."""
        if not self.draws_subgoals:
            return None
        if self._subgoals is None:
            self._subgoals = self.agent.current_subgoals()  # every row's, unnormalised
        if self._subgoals is None:
            return None
        if self.encoder is not None:
            return {"panel": self.encoder.picture(self._subgoals[row], row)}
        return {"ghost": self._subgoals[row]}

    def episode_stats(self, row: int) -> dict:
        if not self._generated[row]:
            return {}
        return {"subgoal_fallback_rate": float(self._fallbacks[row] / self._generated[row])}


VARIANTS = {  # EC-SGIQL test-time ablations (../shared/spec/agents.md 5.2)
    "ours": {"use_filter": True, "disable_subgoals": False},
    "max-value": {"use_filter": False, "disable_subgoals": False},
    "random-sample": {"use_filter": False, "num_samples": 1, "disable_subgoals": False},
    "ec-iql": {"disable_subgoals": True},
}


def apply_overrides(agent, config: EvalConfig, overrides: dict) -> None:
    """EvalConfig keys, ``sgiql.*`` test-time keys of an EC-SGIQL agent (e.g. sgiql.num_samples=64) and
    HIQL's subgoal schedule (iql.subgoal_steps, iql.num_subgoals)."""
    for key, value in overrides.items():
        if key.startswith("iql.") and key.removeprefix("iql.") in TEST_TIME_IQL:
            schedule = subgoal_schedule(agent)[0]
            if schedule is None or schedule is not getattr(agent, "config", None):
                raise ConfigError(f"{key}: only a HIQL checkpoint has this subgoal schedule")
            set_key(agent.config, key.removeprefix("iql."), value)
        elif key.startswith("sgiql."):
            sgiql = getattr(agent, "sgiql", None)
            if sgiql is None:
                raise ConfigError(
                    f"{key}: the checkpoint's agent ({type(agent).__name__}) has no subgoal settings"
                )
            set_key(sgiql, key.removeprefix("sgiql."), value)
            sgiql.check()
        else:
            set_key(config, key, value)
