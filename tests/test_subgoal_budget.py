"""Subgoal budgets follow the evaluation's episode limit, as the reference's per-env tables do.

The presets once fixed 32 subgoals every 25 steps (800 steps: the reference's 1000-step cube episodes)
for every cube count, so in PPP-Cube-1's 500-step episodes HIQL and EC-SGIQL never headed for the goal
itself; the reference gives them 16 there (../shared/spec/agents.md 5.4)."""

import numpy as np
import pytest

from hecrl_agents.acting import DEFAULT_NUM_SUBGOALS, subgoal_budget
from hecrl_agents.config import ConfigError, EvalConfig
from hecrl_agents.ec_agents import ECSGIQL, SGIQLConfig
from hecrl_agents.eit import EITConfig
from hecrl_agents.evaluate import apply_overrides, evaluate, subgoals_for_episode_limit
from hecrl_agents.iql import GCIQL, HIQL, IQLConfig
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_agents.train import _training_settings

PPP1 = "hecrl_envs:HECRL/PPP-Cube-1-v0"


def identity(features: int = 13) -> ObsNormalizer:
    return ObsNormalizer(np.zeros(features), np.ones(features) - 1e-6)


def hiql(**settings) -> HIQL:
    return HIQL((2, 13), 5, identity(), IQLConfig(hidden_dim=32, num_layers=2, **settings), seed=0)


@pytest.mark.parametrize(
    "limit, interval, expected",
    [
        (500, 25, 16),
        (800, 25, 28),
        (1000, 25, 32),
        (1200, 25, 40),
        (1500, 25, 52),
        (2000, 25, 72),
        (1000, 50, 16),
    ],
)
def test_budget_is_the_references_table(limit, interval, expected):
    assert subgoal_budget(limit, interval) == expected


def test_short_episodes_keep_a_fifth_for_the_goal():
    assert subgoal_budget(100, 10) == 8  # the last 20 steps toward the goal
    with pytest.raises(ValueError, match="episode_limit"):
        subgoal_budget(0, 25)


def test_an_open_budget_is_set_for_the_evaluation_and_an_explicit_one_kept():
    agent = hiql()
    with subgoals_for_episode_limit(agent, 500) as budget:
        assert budget == agent.config.num_subgoals == 16
    assert agent.config.num_subgoals is None
    explicit = hiql(num_subgoals=5)
    with subgoals_for_episode_limit(explicit, 500) as budget:
        assert budget == 5
    with subgoals_for_episode_limit(hiql(), None) as budget:  # no limit known: the reference's 32
        assert budget == DEFAULT_NUM_SUBGOALS
    sgiql = ECSGIQL(
        (3, 13), 5, identity(), eit=EITConfig(embed_dim=16, heads=2, hidden_dim=32), sgiql=SGIQLConfig()
    )
    with subgoals_for_episode_limit(sgiql, 800) as budget:
        assert budget == sgiql.sgiql.num_subgoals == 28
    assert sgiql.sgiql.num_subgoals is None
    with subgoals_for_episode_limit(GCIQL((2, 13), 5, identity(), IQLConfig(hidden_dim=32)), 500) as budget:
        assert budget is None  # no subgoals to budget


def test_hiql_heads_for_the_goal_for_the_last_part_of_a_ppp_cube_episode(tmp_path):
    agent = hiql(subgoal_steps=10)
    calls = []
    original = agent.goal_actor.forward
    agent.goal_actor.forward = lambda s, g: calls.append(len(s)) or original(s, g)
    config = EvalConfig(episodes=1, max_steps=50, videos=0, num_envs=1)
    metrics = evaluate(agent, PPP1, {"obs_type": "state"}, config, tmp_path)
    assert metrics["num_subgoals"] == 4  # (50 - 10) // 10: subgoals at t = 0, 10, 20, 30; then the goal
    assert len(calls) == 4


def test_resume_and_hecrl_eval_may_change_the_schedule_of_hiql_only():
    saved = {"agent": "hiql", "iql": {"alpha": 0.1, "subgoal_steps": 25, "num_subgoals": 32}}
    now = {"agent": "hiql", "iql": {"alpha": 0.1, "subgoal_steps": 25, "num_subgoals": None}}
    assert _training_settings(saved, ()) == _training_settings(now, ())
    agent = hiql()
    apply_overrides(agent, EvalConfig(), {"iql.num_subgoals": 16})
    assert agent.config.num_subgoals == 16
    with pytest.raises(ConfigError, match="only a HIQL checkpoint"):
        apply_overrides(
            GCIQL((2, 13), 5, identity(), IQLConfig(hidden_dim=32)), EvalConfig(), {"iql.num_subgoals": 16}
        )
