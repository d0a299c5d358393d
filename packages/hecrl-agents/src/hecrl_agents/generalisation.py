"""Subgoal factoredness (the paper's Table 4) and the object-count generalisation sweep.

Factoredness: from random (start, goal) pairs, take the first subgoal the agent produces at t = 0 and
count the non-agent entities it moves: entities are matched between subgoal and observation by their
identity features (Hungarian assignment), and one counts as moved when its position changes by more
than ``threshold`` (0.04 in the cube envs' x10-scaled coordinates, i.e. 4 mm). A factored subgoal
changes few entities at a time. The reference counts the agent too; the paper's table does not, nor
do we (``count_agent=True`` restores the reference's number).

Sweep: an agent trained on one object count, evaluated unchanged on others, with the per-count
episode limits and subgoal budgets of ../shared/spec/agents.md 5.4. Both run their episodes over a
vector of env workers (``hecrl_agents.episodes``), with results independent of the worker count.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hecrl_data.eval_envs import EpisodePlan

# Cubes: objects -> (max episode steps, num_subgoals); R stays -30.
CUBE_SWEEP = {1: (500, 16), 2: (800, 28), 3: (1000, 32), 4: (1200, 40), 5: (1500, 52), 6: (2000, 72)}
_COUNT = re.compile(r"^(?P<head>.*PPP-Cube-)(?P<n>\d+)(?P<tail>-v\d+)$")


def match_entities(subgoal: np.ndarray, observation: np.ndarray, identity: slice) -> np.ndarray:
    """For each observation entity, the subgoal row with the nearest identity features (one-to-one)."""
    from scipy.optimize import linear_sum_assignment

    cost = np.linalg.norm(observation[:, None, identity] - subgoal[None, :, identity], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    order = np.empty(len(observation), dtype=np.int64)
    order[rows] = cols
    return order


def modified_entities(
    subgoal: np.ndarray,
    observation: np.ndarray,
    threshold: float = 0.04,
    identity: slice = slice(6, None),
    position: slice = slice(0, 3),
    count_agent: bool = False,
) -> int:
    """How many entities ``subgoal`` moves relative to ``observation`` (both (M, F), row 0 the agent)."""
    if subgoal.shape != observation.shape:
        raise ValueError(f"subgoal {subgoal.shape} and observation {observation.shape} differ in shape")
    matched = subgoal[match_entities(subgoal, observation, identity)]
    moved = np.linalg.norm(matched[:, position] - observation[:, position], axis=-1) > threshold
    return int(moved.sum() if count_agent else moved[1:].sum())


def factoredness(
    agent,
    env_id: str,
    env_kwargs: dict,
    pairs: int = 400,
    seed: int = 20_000,
    threshold: float = 0.04,
    count_agent: bool = False,
    num_envs: int | None = None,
) -> dict:
    """Mean number of modified non-agent entities per first subgoal over ``pairs`` random (s, g).

    Pair k is the reset of seed ``seed + k``; the resets run in ``num_envs`` env workers (default: the
    CPU cores) and each wave of pairs gets its first subgoals from one batched ``act``."""
    from hecrl_agents.episodes import EpisodeVector
    from hecrl_agents.evaluate import resolve_num_envs

    if not hasattr(agent, "current_subgoals"):
        raise ValueError(f"{type(agent).__name__} produces no subgoals; factoredness needs EC-SGIQL or HIQL")
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    workers = resolve_num_envs(num_envs, pairs)
    counts, fallbacks = [], 0
    with EpisodeVector(env_id, env_kwargs, EpisodePlan(seed=seed), workers) as vector:
        for first in tqdm(range(0, pairs, workers), desc="factoredness", unit="wave", leave=False):
            wave = range(first, min(first + workers, pairs))
            obs, _ = vector.start(dict(enumerate(wave)))
            rows = np.arange(len(wave))
            agent.reset_episode(rows, np.array(wave))
            observations = obs["observation"][rows]
            agent.act(observations, obs["goal"][rows], rows=rows)
            selection = getattr(agent, "last_selection", None) or {}
            fallbacks += int(np.asarray(selection.get("fallback", torch.zeros(0)).cpu()).sum())
            subgoals = agent.current_subgoals()
            for row in rows:
                counts.append(
                    modified_entities(subgoals[row], observations[row], threshold, count_agent=count_agent)
                )
    counts = np.array(counts)
    histogram = np.bincount(counts, minlength=observations.shape[1])
    return {
        "modified_entities": float(counts.mean()),
        "modified_entities_std": float(counts.std()),
        "histogram": histogram.tolist(),
        "fallback_rate": fallbacks / pairs,
        "pairs": pairs,
        "threshold": threshold,
        "count_agent": count_agent,
    }


def sweep_env_id(env_id: str, objects: int) -> str:
    match = _COUNT.match(env_id)
    if match is None:
        raise ValueError(f"no object-count sweep for {env_id!r}; supported: PPP-Cube-N IDs")
    return f"{match['head']}{objects}{match['tail']}"


def generalisation_sweep(
    agent, env_id: str, env_kwargs: dict, counts, config, out: Path | None = None
) -> dict:
    """Evaluate on every object count in ``counts`` with the per-count limits and subgoal budgets."""
    from hecrl_agents.evaluate import evaluate

    results = {}
    # the subgoal budget lives in SGIQLConfig (EC-SGIQL) or in IQLConfig (HIQL)
    budget = getattr(agent, "sgiql", None) or (
        agent.config if getattr(agent, "hierarchical", False) else None
    )
    saved = None if budget is None else budget.num_subgoals
    try:
        for n in counts:
            if n not in CUBE_SWEEP:
                raise ValueError(f"objects={n}: the sweep covers {sorted(CUBE_SWEEP)}")
            max_steps, num_subgoals = CUBE_SWEEP[n]
            if budget is not None:
                budget.num_subgoals = num_subgoals
            per_count = dataclasses.replace(config, max_steps=max_steps)
            target = sweep_env_id(env_id, n)
            where = None if out is None else out / f"objects_{n}"
            results[n] = evaluate(agent, target, env_kwargs, per_count, where)
            results[n].update(
                env_id=target, max_steps=max_steps, num_subgoals=num_subgoals if budget else None
            )
    finally:
        if budget is not None:
            budget.num_subgoals = saved
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(results, indent=2))
    return results
