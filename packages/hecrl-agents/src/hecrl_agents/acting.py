"""Acting on a vector of envs: per-env-row episode state and per-episode random streams.

An agent that acts for several envs at once keeps, for every env row of the batch, the steps since that
env's reset (HIQL's and EC-SGIQL's subgoal schedules) and the number of the episode it runs. The number
seeds the row's own random generator (EC-SGIQL's candidates, EC-Diffuser's plans), so an episode draws
the same noise whether it runs alone or beside others, and in whichever row: evaluations do not depend
on how many envs run in parallel.

``reset_episode(rows, episodes)`` starts new episodes in some rows (or, with no rows, in every row of
the next batch); ``act(observation, goal, rows=...)`` acts for a subset of the rows (those still
running), one batched call.
"""

from __future__ import annotations

import numpy as np
import torch

# Subgoals per episode where the config leaves it to the episode limit and no limit is known: the
# reference's value for its 1000-step cube episodes (../shared/spec/agents.md 5.4).
DEFAULT_NUM_SUBGOALS = 32


def subgoal_budget(episode_limit: int, interval: int) -> int:
    """How many subgoals an episode of ``episode_limit`` steps gets, one every ``interval`` steps. The
    reference leaves the final 100 steps (episodes under 1000 steps) or 200 steps to head for the goal
    itself (spec 5.4: 500 -> 16, 800 -> 28, 1000 -> 32, 1200 -> 40, 1500 -> 52, 2000 -> 72 at 25 steps
    a subgoal; Scene 1000 -> 16 at 50); episodes under 500 steps keep their final fifth for the goal."""
    if episode_limit < 1 or interval < 1:
        raise ValueError(f"episode_limit={episode_limit} and interval={interval} must both be >= 1")
    final = min(100 if episode_limit < 1000 else 200, episode_limit // 5)
    return (episode_limit - final) // interval


def num_subgoals(configured: int | None) -> int:
    """The subgoal budget to act with: the configured one, else DEFAULT_NUM_SUBGOALS (evaluate() sets an
    unconfigured budget from the env's episode limit for the evaluation)."""
    return DEFAULT_NUM_SUBGOALS if configured is None else configured


def episode_seed(seed: int, episode: int) -> int:
    """A 64-bit seed for (``seed``, ``episode``), well mixed: neighbouring episodes get unrelated streams."""
    if seed < 0 or episode < 0:
        raise ValueError(f"seed={seed} and episode={episode} must both be >= 0")
    low, high = np.random.SeedSequence([seed, episode]).generate_state(2, dtype=np.uint32)
    return int(low) | (int(high) << 32)


class RowActing:
    """Per-row episode bookkeeping for agents (a mixin): ``_t`` steps since reset, ``_episode`` numbers,
    ``_generators`` the rows' random streams (made on first use), ``_subgoal`` a per-row tensor."""

    _t: np.ndarray | None = None
    _subgoal: torch.Tensor | None = None

    def reset_episode(self, rows=None, episodes=None) -> None:
        """Start new episodes: in every env row (``rows`` None: the batch is sized on the next ``act``) or
        in the env rows ``rows``, numbered ``episodes`` (default: the row numbers). The numbers seed the
        rows' random streams. Call it at every env reset; rows beyond the batch restart every row."""
        if rows is None:
            self._t = None
            self._subgoal = None
            self._first_episodes = None if episodes is None else np.asarray(episodes, dtype=np.int64)
            return
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        episodes = rows if episodes is None else np.atleast_1d(np.asarray(episodes, dtype=np.int64))
        if episodes.shape != rows.shape:
            raise ValueError(f"{len(episodes)} episode numbers for {len(rows)} rows; give one per row")
        if self._t is None or rows.max(initial=-1) >= len(self._t):
            self._first_episodes = None
            self._size_rows(int(rows.max(initial=-1)) + 1)
        self._restart_rows(rows, episodes)

    def _size_rows(self, size: int) -> None:
        """Every row afresh (subclasses add their own per-row state)."""
        first = getattr(self, "_first_episodes", None)
        self._t = np.zeros(size, dtype=np.int64)
        self._episode = first.copy() if first is not None and len(first) == size else np.arange(size)
        self._generators: list[torch.Generator | None] = [None] * size
        self._subgoal = None

    def _restart_rows(self, rows: np.ndarray, episodes: np.ndarray) -> None:
        self._t[rows] = 0
        self._episode[rows] = episodes
        for row in rows:
            self._generators[row] = None

    def _acting_rows(self, batch: int, rows=None) -> np.ndarray:
        """The env rows an ``act`` on ``batch`` rows refers to: ``rows``, or every row (then a batch of
        another size than before starts every row afresh)."""
        if rows is None:
            if self._t is None or len(self._t) != batch:
                self._size_rows(batch)
            return np.arange(batch)
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        if len(rows) != batch:
            raise ValueError(f"rows {rows.tolist()} name {len(rows)} envs; the observations are for {batch}")
        if self._t is None or rows.max(initial=-1) >= len(self._t) or rows.min(initial=0) < 0:
            size = 0 if self._t is None else len(self._t)
            raise ValueError(
                f"rows {rows.tolist()} were not started (the agent tracks {size} env rows): call "
                "reset_episode(rows, episodes) when those envs reset"
            )
        return rows

    def _row_generators(self, rows: np.ndarray, seed: int, device: torch.device) -> list[torch.Generator]:
        """Each row's generator, seeded from (``seed``, its episode number) on first use."""
        out = []
        for row in rows:
            gen = self._generators[row]
            if gen is None or gen.device != torch.device(device):
                gen = torch.Generator(device).manual_seed(episode_seed(seed, int(self._episode[row])))
                self._generators[row] = gen
            out.append(gen)
        return out

    def _subgoal_rows(self, goal: torch.Tensor) -> torch.Tensor:
        """The per-row subgoal tensor (rows, *goal.shape[1:]), new when its shape or device changes."""
        shape = (len(self._t), *goal.shape[1:])
        if self._subgoal is None or self._subgoal.shape != shape or self._subgoal.device != goal.device:
            self._subgoal = torch.zeros(shape, dtype=goal.dtype, device=goal.device)
        return self._subgoal
