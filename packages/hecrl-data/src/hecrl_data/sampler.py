"""Goal-conditioned batches with hindsight relabelling (the paper's IQL / HIQL / SGIQL data pipeline).

A batch row is a transition (s_i, a_i, s_{i+1}) of one episode, chosen by picking an episode uniformly
and then i uniformly among its T transitions, plus goals drawn from frames of the *same* episode
(frames are indexed 0..T; frame T is the final observation):

- value goals (V and Q losses), paper default: with p_next = 0.2 the next frame i + 1, with
  p_future = 0.8 a uniform frame of [i + 1, T];
- policy goals (actor and subgoal model), paper default: uniform on [i + 1, T];
- optional: p_random (a uniform frame of a uniform episode) and geometric future offsets
  (i + Geometric(1 - discount), capped at T) instead of uniform ones;
- subgoal target: frame min(i + K, t_policy_goal), K = 50 (when the policy goal is a random frame of
  another episode, min(i + K, T));
- reward: ``env.compute_reward(achieved_goal[i + 1], achieved_goal[t_value_goal])``, i.e. the env's own
  vectorised success test (0 when it holds, else -1); ``masks`` are 1 (no terminal at the goal, as in
  the paper) unless ``done_on_success``.

States and latents (float frames) come from a ``FrameStore``: in RAM or memory-mapped from the
dataset's memmap cache (``storage``), with bit-identical batches either way; float16 frames are
returned as float32. Pixel observations are read from disk: the sampler keeps a pool of decompressed
episodes that a background thread keeps refreshing (see ``EpisodePool``). Which episodes are in the pool
when depends on that thread's timing, so pool-backed batches are not reproducible from the seed alone
(the others are).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError
from hecrl_data.pool import EpisodePool
from hecrl_data.storage import open_store


@dataclass
class GoalDistribution:
    """Where relabelled goals come from; the three probabilities must sum to 1."""

    p_next: float = 0.0
    """Probability of the next frame i + 1."""
    p_future: float = 1.0
    """Probability of a future frame of the same episode (uniform, or geometric if ``geometric``)."""
    p_random: float = 0.0
    """Probability of a uniformly random frame of a uniformly random episode."""
    geometric: bool = False
    """Future offsets ~ Geometric(1 - discount) instead of uniform on [i + 1, T]."""
    discount: float = 0.99
    """Discount of the geometric offsets."""

    def __post_init__(self):
        probs = (self.p_next, self.p_future, self.p_random)
        if min(probs) < 0 or abs(sum(probs) - 1.0) > 1e-6:
            raise ValueError(
                f"goal probabilities (p_next, p_future, p_random) = {probs} must be >= 0 and sum to 1"
            )
        if self.geometric and not 0.0 < self.discount < 1.0:
            raise ValueError(f"discount={self.discount} must be in (0, 1) for geometric offsets")


def value_goals() -> GoalDistribution:
    """The paper's value-goal distribution: 0.2 next frame, 0.8 uniform future frame."""
    return GoalDistribution(p_next=0.2, p_future=0.8, p_random=0.0)


def policy_goals() -> GoalDistribution:
    """The paper's policy-goal distribution: a uniform future frame."""
    return GoalDistribution(p_next=0.0, p_future=1.0, p_random=0.0)


@dataclass
class SamplerConfig:
    """How goal-conditioned batches are drawn (defaults: the paper's)."""

    batch_size: int = 512
    """Rows per batch."""
    value_goals: GoalDistribution = field(default_factory=value_goals)
    """Goal distribution for the value functions."""
    policy_goals: GoalDistribution = field(default_factory=policy_goals)
    """Goal distribution for the policy and the subgoal model."""
    subgoal_steps: int = 50
    """K: the subgoal target is frame min(i + K, policy goal)."""
    observation_key: str = "observations/observation"
    """The observation agents see (states or images); goals are frames of the same key (G = S)."""
    achieved_goal_key: str = "observations/achieved_goal"
    """What the env's success test compares (compute_reward(achieved[i + 1], achieved[goal]))."""
    done_on_success: bool = False
    """masks = 0 where the reward is 0 (the paper keeps bootstrapping: False)."""
    pool_episodes: int = 32
    """Disk-backed observations only: decompressed episodes kept in the sampling pool."""


class GoalConditionedSampler:
    """Draws relabelled batches from one split of a dataset; see the module docstring."""

    def __init__(
        self,
        dataset: Dataset,
        config: SamplerConfig | None = None,
        split: str = "train",
        seed: int | None = None,
        in_memory: bool | None = None,
        reward_fn=None,
        storage: str = "auto",
        cache_dir: str | None = None,
        resident_limit: int | None = None,
    ):
        """``in_memory``: observations from the store (default for float frames) or from a pool of
        decompressed episodes (default for images). ``storage``, ``cache_dir``, ``resident_limit``: where
        the store keeps its arrays (see ``hecrl_data.storage.open_store``)."""
        self.config = config or SamplerConfig()
        self.rng = np.random.default_rng(seed)
        self.dataset = dataset
        cfg = self.config
        keys = dataset.keys()
        for key in (cfg.observation_key, cfg.achieved_goal_key):
            if key not in keys:
                raise DatasetError(
                    f"{dataset.root}: no key {key!r} to sample from; the dataset has {sorted(keys)}"
                )
        obs_spec = keys[cfg.observation_key]
        is_image = np.dtype(obs_spec["dtype"]).kind == "u" and len(obs_spec["shape"]) >= 3
        self.in_memory = not is_image if in_memory is None else in_memory
        stored = ["actions", cfg.achieved_goal_key] + ([cfg.observation_key] if self.in_memory else [])
        self.store = open_store(dataset, stored, split, storage, cache_dir, resident_limit)
        self.actions = self.store.arrays["actions"]
        self.achieved = self.store.arrays[cfg.achieved_goal_key]
        lengths = self.store.lengths
        self.lengths = lengths  # transitions per episode, by position in the split
        self.episode_ids = self.store.episodes  # position -> episode index on disk
        self._positions = np.zeros(self.episode_ids.max() + 1, dtype=np.int64)
        self._positions[self.episode_ids] = np.arange(len(self.episode_ids))
        self.frame_offsets = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])
        self.action_offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        if cfg.batch_size > int(lengths.sum()):
            raise ValueError(
                f"batch_size={cfg.batch_size} is larger than the split's {int(lengths.sum())} transitions"
            )
        if self.in_memory:
            self.observations = self.store.arrays[cfg.observation_key]
            self.pool = None
        else:
            self.observations = None
            self.pool = EpisodePool(
                dataset, split, cfg.observation_key, cfg.pool_episodes, seed=self.rng.integers(2**63)
            )
        dtype = np.dtype(obs_spec["dtype"])
        self._widen = dtype.kind == "f" and dtype.itemsize < 4  # float16 storage: float32 batches
        if reward_fn is None:
            env = dataset.make_env()
            reward_fn = env.unwrapped.compute_reward
        self.reward_fn = reward_fn

    # ----- goal indices -----
    def _goal_frames(self, dist: GoalDistribution, episodes: np.ndarray, i: np.ndarray, allowed: np.ndarray):
        """Goal frame index within each row's episode, and the episode it belongs to."""
        n = len(i)
        T = self.lengths[episodes]
        if dist.geometric:
            future = np.minimum(i + self.rng.geometric(1.0 - dist.discount, n), T)
        else:
            future = self.rng.integers(i + 1, T + 1)
        kind = self.rng.choice(3, size=n, p=[dist.p_next, dist.p_future, dist.p_random])
        goal = np.where(kind == 0, i + 1, future)
        goal_episode = episodes.copy()
        random_rows = kind == 2
        if random_rows.any():
            other = allowed[self.rng.integers(len(allowed), size=random_rows.sum())]
            goal_episode[random_rows] = other
            goal[random_rows] = self.rng.integers(0, self.lengths[other] + 1)
        return goal, goal_episode

    # ----- batches -----
    def sample(self, batch_size: int | None = None) -> dict[str, np.ndarray]:
        """A batch of numpy arrays: observations, actions, next_observations, rewards, masks,
        value_goals, policy_goals, subgoals (and the frame indices they came from)."""
        cfg = self.config
        batch_size = cfg.batch_size if batch_size is None else batch_size
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        snapshot = None if self.pool is None else self.pool.snapshot()
        allowed = np.arange(len(self.lengths)) if snapshot is None else self._positions[list(snapshot)]
        episodes = allowed[self.rng.integers(len(allowed), size=batch_size)]
        i = self.rng.integers(0, self.lengths[episodes])
        v_goal, v_episode = self._goal_frames(cfg.value_goals, episodes, i, allowed)
        p_goal, p_episode = self._goal_frames(cfg.policy_goals, episodes, i, allowed)
        T = self.lengths[episodes]
        same = p_episode == episodes
        sub = np.where(same, np.minimum(i + cfg.subgoal_steps, p_goal), np.minimum(i + cfg.subgoal_steps, T))

        frames = self.frame_offsets
        achieved_next = self.achieved[frames[episodes] + i + 1]
        achieved_goal = self.achieved[frames[v_episode] + v_goal]
        rewards = np.asarray(self.reward_fn(achieved_next, achieved_goal, {}), dtype=np.float32)
        masks = (
            (rewards != 0.0).astype(np.float32) if cfg.done_on_success else np.ones(batch_size, np.float32)
        )
        batch = {
            "observations": self._frames(episodes, i, snapshot),
            "actions": self.actions[self.action_offsets[episodes] + i],
            "next_observations": self._frames(episodes, i + 1, snapshot),
            "rewards": rewards,
            "masks": masks,
            "value_goals": self._frames(v_episode, v_goal, snapshot),
            "policy_goals": self._frames(p_episode, p_goal, snapshot),
            "subgoals": self._frames(episodes, sub, snapshot),
            "episode": episodes,
            "t": i,
            "value_goal_t": v_goal,
            "value_goal_episode": v_episode,
            "policy_goal_t": p_goal,
            "policy_goal_episode": p_episode,
            "subgoal_t": sub,
        }
        if self.pool is not None:
            self.pool.batch_done()
        self.store.batch_done()
        return batch

    def close(self) -> None:
        """Stop the pool's reader thread (disk-backed observations only)."""
        if self.pool is not None:
            self.pool.close()

    def sample_torch(self, batch_size: int | None = None, device: str = "cpu") -> dict:
        """``sample`` as torch tensors on ``device`` (pinned memory when the device is CUDA)."""
        import torch

        out = {}
        for key, value in self.sample(batch_size).items():
            tensor = torch.from_numpy(np.ascontiguousarray(value))
            if str(device).startswith("cuda"):
                tensor = tensor.pin_memory().to(device, non_blocking=True)
            out[key] = tensor.to(device)
        return out

    def _frames(self, episodes: np.ndarray, t: np.ndarray, snapshot: dict | None) -> np.ndarray:
        """Frames t of episodes (positions in this split), from the store or from the pool snapshot."""
        if snapshot is None:
            frames = self.observations[self.frame_offsets[episodes] + t]
        else:
            first = snapshot[int(self.episode_ids[episodes[0]])]
            frames = np.empty((len(t), *first.shape[1:]), dtype=first.dtype)
            for position in np.unique(episodes):
                rows = episodes == position
                frames[rows] = snapshot[int(self.episode_ids[position])][t[rows]]
        return frames.astype(np.float32) if self._widen else frames
