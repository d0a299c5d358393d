"""Offline probes of a goal-conditioned IQL-family agent on held-out episodes: is it learning what it should?

Rollout success answers "does it work"; these answer "which part does not", from validation episodes
of the dataset alone (no env steps but the success test):

- ``value_rank``: Spearman correlation of V(s_i, g) with minus the steps until the goal's success test
  first holds (g = frame j > i of the same episode). A value function that has learnt the task orders
  states by how far they are from the goal: close to 1 is good, 0 is noise.
- ``value_rank_far``: the same on the pairs whose goal does not already hold at s_{i+1}.
- ``q_rank_far``: ``value_rank_far`` for Q1(s_i, a_i, g) at the data's action: V regresses on the
  target critics, so a critic that orders far goals late holds V back.
- ``bc_mse``: the actor's squared error to the data action (policy goals: a uniform future frame), as
  the training's ``actor/bc_mse`` but on unseen episodes.
- ``q_data_minus_random``: Q1(s, a_data, g) - Q1(s, a_uniform, g). The data action moves toward the
  future goal, a random one does not: a critic that tells actions apart gives a positive gap.
- ``q_policy_minus_data``: Q1(s, pi(s, g), g) - Q1(s, a_data, g): what the actor gains on its critic.
- ``q_action_grad``: mean |dQ1/da| at the policy's action, divided by mean |Q1|: the size of the
  gradient the actor's normalised Q term receives (zero when Q ignores the action).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hecrl_data.dataset import Dataset

OBS_KEY = "observations/observation"
ACHIEVED_KEY = "observations/achieved_goal"


@dataclass
class ProbePairs:
    """(s_i, a_i, g = s_j) pairs from held-out episodes, with the steps until g's success test holds."""

    observations: np.ndarray
    actions: np.ndarray
    goals: np.ndarray
    steps_to_goal: np.ndarray
    """First k - i with k > i whose achieved goal passes the success test against frame j (k <= j)."""


def probe_pairs(
    dataset: Dataset, split: str = "val", pairs_per_episode: int = 32, seed: int = 0, reward_fn=None
) -> ProbePairs:
    """Random (i, j > i) pairs of every episode of ``split``; j uniform on [i + 1, T] as policy goals are."""
    rng = np.random.default_rng(seed)
    if reward_fn is None:
        reward_fn = dataset.make_env().unwrapped.compute_reward
    episodes = dataset.episodes(split)
    if not episodes:
        raise ValueError(f"{dataset.root} has no {split!r} episodes to probe on")
    out = {"observations": [], "actions": [], "goals": [], "steps_to_goal": []}
    for index in episodes:
        ep = dataset.episode(index, split)
        obs, actions, achieved = ep[OBS_KEY], ep["actions"], ep[ACHIEVED_KEY]
        T = len(actions)
        i = rng.integers(0, T, size=pairs_per_episode)
        j = rng.integers(i + 1, T + 1)
        for a, b in zip(i, j, strict=True):
            later = achieved[a + 1 : b + 1]
            holds = np.asarray(reward_fn(later, np.repeat(achieved[b][None], len(later), 0), {})) == 0
            out["steps_to_goal"].append(int(np.argmax(holds)) + 1)
            out["observations"].append(obs[a])
            out["actions"].append(actions[a])
            out["goals"].append(obs[b])
    return ProbePairs(**{k: np.stack(v) if k != "steps_to_goal" else np.array(v) for k, v in out.items()})


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    from scipy.stats import spearmanr

    if len(x) < 3 or np.all(x == x[0]) or np.all(y == y[0]):
        return float("nan")
    return float(spearmanr(x, y).statistic)


def probe(agent, pairs: ProbePairs, seed: int = 0, chunk: int = 1024) -> dict[str, float]:
    """The probes of the module docstring for ``agent`` (GCIQL, EC-IQL or EC-SGIQL; HIQL: the value
    probes only, its actor acts toward subgoals, not toward the pairs' far goals)."""
    if getattr(agent, "hierarchical", False):
        return value_probes(agent, pairs, chunk)
    generator = torch.Generator().manual_seed(seed)
    device = agent.normalizer.mean.device
    parts: dict[str, list] = {k: [] for k in ("v", "bc", "q_data", "q_rand", "q_pi", "grad", "q_abs")}
    for start in range(0, len(pairs.actions), chunk):
        rows = slice(start, start + chunk)
        s, g = agent.prepare(pairs.observations[rows]), agent.prepare(pairs.goals[rows])
        a = torch.as_tensor(pairs.actions[rows], dtype=torch.float32, device=device)
        random_a = (torch.rand(a.shape, generator=generator) * 2 - 1).to(device)
        with torch.no_grad(), agent.autocast():
            parts["v"].append(agent.value(s, g).float())
            pi = agent.actor(s, g).float()
            parts["bc"].append((pi - a).square().mean(-1))
            parts["q_data"].append(agent.critic.q1(s, a, g).float())
            parts["q_rand"].append(agent.critic.q1(s, random_a, g).float())
        pi = pi.detach().requires_grad_(True)
        with agent.autocast():
            q_pi = agent.critic.q1(s, pi, g).float()
        (grad,) = torch.autograd.grad(q_pi.sum(), pi)
        parts["q_pi"].append(q_pi.detach())
        parts["grad"].append(grad.abs().mean(-1))
        parts["q_abs"].append(q_pi.detach().abs())
    got = {k: torch.cat(v).cpu().numpy().astype(np.float64) for k, v in parts.items()}
    steps = pairs.steps_to_goal
    far = steps > 1
    return {
        "value_rank": _spearman(got["v"], -steps),
        "value_rank_far": _spearman(got["v"][far], -steps[far]),
        "value_mean": float(got["v"].mean()),
        "q_rank_far": _spearman(got["q_data"][far], -steps[far]),
        "bc_mse": float(got["bc"].mean()),
        "q_data_minus_random": float((got["q_data"] - got["q_rand"]).mean()),
        "q_policy_minus_data": float((got["q_pi"] - got["q_data"]).mean()),
        "q_action_grad": float(got["grad"].mean() / (got["q_abs"].mean() + 1e-6)),
        "pairs": int(len(steps)),
    }


def value_probes(agent, pairs: ProbePairs, chunk: int = 1024) -> dict[str, float]:
    """``value_rank``, ``value_rank_far`` and ``value_mean`` alone (any agent with ``value``)."""
    values = []
    for start in range(0, len(pairs.actions), chunk):
        rows = slice(start, start + chunk)
        s, g = agent.prepare(pairs.observations[rows]), agent.prepare(pairs.goals[rows])
        with torch.no_grad(), agent.autocast():
            values.append(agent.value(s, g).float())
    v = torch.cat(values).cpu().numpy().astype(np.float64)
    steps = pairs.steps_to_goal
    far = steps > 1
    return {
        "value_rank": _spearman(v, -steps),
        "value_rank_far": _spearman(v[far], -steps[far]),
        "value_mean": float(v.mean()),
        "pairs": int(len(steps)),
    }
