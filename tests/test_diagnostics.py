"""The offline probes of hecrl_agents.diagnostics (issue 17's diagnosis of runs that do not learn)."""

from __future__ import annotations

from contextlib import nullcontext

import numpy as np
import pytest
import torch

from hecrl_agents.diagnostics import ACHIEVED_KEY, OBS_KEY, probe, probe_pairs
from hecrl_agents.ec_agents import ECIQL
from hecrl_agents.eit import EITConfig
from hecrl_agents.iql import GCIQL, IQLConfig
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_data.dataset import write_dataset


def within_half(achieved, goal, info):
    """0 where the achieved position is within 0.5 of the goal, else -1 (the envs' sparse reward)."""
    return -(np.abs(achieved - goal)[..., 0] > 0.5).astype(np.float32)


def walk(tmp_path, episodes=3, T=20):
    """A point walking +1 per step along a line: the goal frame j is exactly j - i steps from frame i."""
    arrays = []
    for e in range(episodes):
        x = (np.arange(T + 1, dtype=np.float32) + 100 * e)[:, None]
        arrays.append({OBS_KEY: x, ACHIEVED_KEY: x.copy(), "actions": np.ones((T, 1), np.float32)})
    return write_dataset(tmp_path / "walk", arrays, {"env_id": "synthetic"}, split="val")


class Oracle:
    """The probe interface with known answers: V = -(steps to the goal), Q prefers the data action +1."""

    def __init__(self, policy_action: float = 1.0):
        self.normalizer = ObsNormalizer(np.zeros(1), np.ones(1))
        self.policy_action = policy_action
        self.critic = self

    def prepare(self, x):
        return torch.as_tensor(np.asarray(x), dtype=torch.float32)

    def autocast(self):
        return nullcontext()

    def value(self, s, g):
        return -(g - s)[:, 0]

    def actor(self, s, g):
        return torch.full((len(s), 1), self.policy_action)

    def q1(self, s, a, g):
        return -(g - s - a)[:, 0].abs() - (a[:, 0] - 1).square()


def test_probe_pairs_count_the_steps_until_the_goal_test_first_holds(tmp_path):
    pairs = probe_pairs(walk(tmp_path), pairs_per_episode=16, seed=1, reward_fn=within_half)
    assert len(pairs.steps_to_goal) == 3 * 16
    distance = (pairs.goals - pairs.observations)[:, 0]
    assert np.all(distance >= 1), "goals are strictly later frames of the same episode"
    np.testing.assert_array_equal(pairs.steps_to_goal, distance.astype(int))


def test_the_probes_read_an_oracle_correctly(tmp_path):
    pairs = probe_pairs(walk(tmp_path), pairs_per_episode=16, seed=1, reward_fn=within_half)
    good = probe(Oracle(policy_action=1.0), pairs)
    assert good["value_rank"] == pytest.approx(1.0)
    assert good["value_rank_far"] == pytest.approx(1.0)
    assert good["q_rank_far"] == pytest.approx(1.0)  # Q1 at the data action orders far goals too
    assert good["bc_mse"] == pytest.approx(0.0)
    assert good["q_data_minus_random"] > 0.5  # random actions in [-1, 1] lose to the data's +1
    assert good["q_policy_minus_data"] == pytest.approx(0.0)
    bad = probe(Oracle(policy_action=-1.0), pairs)
    assert bad["bc_mse"] == pytest.approx(4.0)
    assert bad["q_policy_minus_data"] < 0
    assert bad["q_action_grad"] > 0


def test_a_value_that_ignores_the_goal_ranks_nothing(tmp_path):
    pairs = probe_pairs(walk(tmp_path), pairs_per_episode=16, seed=1, reward_fn=within_half)
    blind = Oracle()
    blind.value = lambda s, g: torch.zeros(len(s))
    assert np.isnan(probe(blind, pairs)["value_rank"])


@pytest.mark.parametrize("agent_class", [GCIQL, ECIQL])
def test_the_probes_run_on_the_agents(tmp_path, agent_class):
    """Untrained agents of both families: every probe is a finite number; EC-IQL's zero-initialised action
    conditioning gives its actor no Q gradient before training (issue 17's candidate cause)."""
    rng = np.random.default_rng(0)
    arrays = []
    for _ in range(2):
        obs = rng.normal(size=(13, 2, 4)).astype(np.float32)
        arrays.append(
            {OBS_KEY: obs, ACHIEVED_KEY: obs[:, :, :1].reshape(13, 2), "actions": rng.uniform(-1, 1, (12, 3))}
        )
    dataset = write_dataset(tmp_path / "random", arrays, {"env_id": "synthetic"}, split="val")

    def reward(achieved, goal, info):
        return -(np.linalg.norm(achieved - goal, axis=-1) > 0.5).astype(np.float32)

    pairs = probe_pairs(dataset, pairs_per_episode=8, reward_fn=reward)
    normalizer = ObsNormalizer(np.zeros(4), np.ones(4))
    if agent_class is GCIQL:
        agent = GCIQL((2, 4), 3, normalizer, IQLConfig(hidden_dim=32, num_layers=2), seed=0)
    else:
        agent = ECIQL((2, 4), 3, normalizer, eit=EITConfig(embed_dim=16, heads=2, hidden_dim=32), seed=0)
    result = probe(agent, pairs)
    assert result["pairs"] == 16
    for key, value in result.items():
        if key not in ("value_rank", "value_rank_far", "q_rank_far"):  # near-constant V or Q: maybe nan
            assert np.isfinite(value), key
    if agent_class is ECIQL:
        assert result["q_action_grad"] == 0.0
        assert np.isnan(result["q_rank_far"]), "an untrained EIT critic is constant: it ranks nothing"
    else:
        assert np.isfinite(result["q_rank_far"])
        assert result["q_action_grad"] > 0.0


def test_the_subgoal_distribution_script_counts_moved_cubes_and_heights():
    """experiments/diagnostics/subgoal_distribution.py (row c's in-distribution check): a subgoal that
    moves one cube by 1 (x10 scale) counts 1, an unchanged one 0; heights are the cubes' z'."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "experiments" / "diagnostics" / "subgoal_distribution.py"
    spec = importlib.util.spec_from_file_location("subgoal_distribution", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    identity = np.eye(4, dtype=np.float32)  # agent and three cubes, one-hot identities after 6 features
    s = np.concatenate([np.zeros((4, 6), np.float32), identity], axis=1)
    s[1:, 2] = 0.2  # cubes on the table
    moved = s.copy()
    moved[2, 0] += 1.0
    states, subgoals = np.stack([s, s]), np.stack([s, moved[[0, 3, 2, 1]]])  # entity order is free
    row, arrays = module.describe("test", 0, states, subgoals, np.array([0.0, 1.0]))
    assert arrays["counts"].tolist() == [0, 1]
    assert row["modified_cubes"] == 0.5 and row["histogram"] == "1 1 0 0"
    assert row["cube_z_median"] == pytest.approx(0.2) and row["cube_z_off_table"] == 0.0
    assert row["nearest_frame_median"] == 0.5


def test_the_per_seed_script_prints_one_row_per_evaluation(tmp_path, capsys):
    """experiments/diagnostics/per_seed.py: the numbers the docs' per-seed tables quote, and a clear
    error for a run without a result file."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).parents[1] / "experiments" / "diagnostics" / "per_seed.py"
    spec = importlib.util.spec_from_file_location("per_seed", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    (tmp_path / "gciql").mkdir()
    evaluations = [{"step": 2500, "success": 0.1, "interaction_rate": 0.0}, {"step": 5000, "success": 0.45}]
    (tmp_path / "gciql" / "seed_2.json").write_text(json.dumps({"evaluations": evaluations}))
    module.main([str(tmp_path), "gciql/2", "--keys", "success,interaction_rate"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[2:] == ["| gciql/2 | 2,500 | 10 | 0.00 |", "| gciql/2 | 5,000 | 45 | - |"]
    with pytest.raises(SystemExit, match="expected METHOD/SEED with a result file"):
        module.main([str(tmp_path), "gciql/0"])
