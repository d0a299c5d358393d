"""GCIQL and HIQL: deterministic updates, Polyak targets, a learning signal, checkpoints, predict()."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from hecrl_agents.iql import GCIQL, HIQL, IQLConfig
from hecrl_agents.normalizer import ObsNormalizer


def fake_batch(rng, b=64, shape=(3, 5), action_dim=5):
    def obs():
        return rng.normal(size=(b, *shape)).astype(np.float32)

    return {
        "observations": obs(),
        "next_observations": obs(),
        "value_goals": obs(),
        "policy_goals": obs(),
        "subgoals": obs(),
        "actions": rng.uniform(-1, 1, (b, action_dim)).astype(np.float32),
        "rewards": -(rng.uniform(size=b) < 0.8).astype(np.float32),
        "masks": np.ones(b, np.float32),
    }


def make(cls, seed=0, **cfg):
    normalizer = ObsNormalizer(np.zeros(5), np.ones(5))
    return cls((3, 5), 5, normalizer, IQLConfig(**cfg), seed=seed)


@pytest.mark.parametrize("cls", [GCIQL, HIQL])
def test_update_is_deterministic_finite_and_polyak(cls):
    batch = fake_batch(np.random.default_rng(0))
    a, b = make(cls), make(cls)
    before = [p.clone() for p in a.target_critic.parameters()]
    online_before = [p.clone() for p in a.critic.parameters()]
    ma, mb = a.update(batch), b.update(batch)
    assert ma == mb and all(np.isfinite(v) for v in ma.values())
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    # targets: (1 - 0.005) * old target + 0.005 * the critic after its step (old target == old critic here)
    for target, old, online in zip(a.target_critic.parameters(), before, a.critic.parameters(), strict=True):
        torch.testing.assert_close(target, 0.995 * old + 0.005 * online)
    assert any(not torch.equal(o, n) for o, n in zip(online_before, a.critic.parameters(), strict=True))
    assert not torch.equal(make(cls, seed=1).actor.net[0].weight, a.actor.net[0].weight)


def test_hiql_awr_weighting_switch():
    batch = fake_batch(np.random.default_rng(1))
    fixed, ref = make(HIQL), make(HIQL, awr_reference_broadcast=True)
    m_fixed, m_ref = fixed.update(batch), ref.update(batch)
    assert m_fixed["goal_actor/loss"] != pytest.approx(m_ref["goal_actor/loss"])


def test_hiql_subgoal_schedule():
    agent = make(HIQL, subgoal_steps=3, num_subgoals=2)
    obs = np.random.default_rng(2).normal(size=(1, 3, 5)).astype(np.float32)
    calls = []
    original = agent.goal_actor.forward
    agent.goal_actor.forward = lambda s, g: calls.append(1) or original(s, g)
    agent.reset_episode()
    for _ in range(10):
        agent.act(obs, obs)
    assert len(calls) == 2  # at t = 0 and t = 3; from t = 6 on the goal itself


def test_hiql_subgoal_schedule_is_per_env():
    agent = make(HIQL, subgoal_steps=3, num_subgoals=2)
    obs = np.random.default_rng(2).normal(size=(2, 3, 5)).astype(np.float32)
    seen = []
    original = agent.goal_actor.forward
    agent.goal_actor.forward = lambda s, g: seen.append(len(s)) or original(s, g)
    agent.reset_episode()
    for t in range(8):
        if t == 4:
            agent.reset_episode(rows=[1])  # env 1 restarts; env 0 carries on
        agent.act(obs, obs)
    assert agent._t.tolist() == [8, 4]
    assert len(seen) == 4  # t = 0, 3 (both envs); env 1 again at its t = 0 and 3 (global 4 and 7)
    batch = {"observation": obs, "goal": obs}
    agent.predict(batch, episode_start=np.array([False, True]))
    assert agent._t.tolist() == [9, 1]
    agent.act(obs[:1], obs[:1])  # a different number of envs starts every env afresh
    assert agent._t.tolist() == [1]


def chain_dataset(n=12, episodes=60, seed=0):
    """A 1-D chain: state k in 0..n-1 as a one-hot row; actions -1, 0, +1 move (or stay)."""
    rng = np.random.default_rng(seed)
    frames, actions = [], []
    for _ in range(episodes):
        k = rng.integers(n)
        ep_frames, ep_actions = [k], []
        for _ in range(30):
            step = rng.choice([-1, 0, 1])
            k = int(np.clip(k + step, 0, n - 1))
            ep_frames.append(k)
            ep_actions.append(step)
        frames.append(ep_frames)
        actions.append(ep_actions)
    return np.array(frames), np.array(actions, dtype=np.float32)


def test_value_learns_steps_to_goal_on_a_chain():
    n = 12
    frames, actions = chain_dataset(n)
    eye = np.eye(n, dtype=np.float32)
    rng = np.random.default_rng(0)
    config = IQLConfig(alpha=1.0, hidden_dim=128, num_layers=2, target_update_rate=0.05, lr=1e-3)
    agent = GCIQL((1, n), 1, ObsNormalizer(np.zeros(n), np.ones(n)), config, seed=0)
    episodes, T = frames.shape[0], actions.shape[1]
    for _ in range(600):
        e = rng.integers(episodes, size=256)
        i = rng.integers(0, T, size=256)
        g = np.where(rng.uniform(size=256) < 0.2, i + 1, rng.integers(i + 1, T + 1))
        nxt, goal = frames[e, i + 1], frames[e, g]
        agent.update(
            {
                "observations": eye[frames[e, i]][:, None],
                "next_observations": eye[nxt][:, None],
                "value_goals": eye[goal][:, None],
                "policy_goals": eye[goal][:, None],
                "subgoals": eye[goal][:, None],
                "actions": actions[e, i][:, None],
                "rewards": np.where(nxt == goal, 0.0, -1.0).astype(np.float32),
                "masks": np.ones(256, np.float32),
            }
        )
    s, g = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v = agent.values(eye[s.ravel()][:, None], eye[g.ravel()][:, None])
    distance = np.abs(s - g).ravel()
    covered = distance <= 6  # pairs that 30-step random walks connect often enough to learn from
    corr = np.corrcoef(v[covered], distance[covered])[0, 1]
    assert corr < -0.5, corr  # about -0.65 with this seed after 600 updates


def test_checkpoint_round_trip(tmp_path):
    batch = fake_batch(np.random.default_rng(3))
    agent = make(HIQL)
    agent.update(batch)
    torch.save(agent.checkpoint(), tmp_path / "ckpt.pt")
    restored = make(HIQL, seed=5)
    restored.load_checkpoint(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    obs = batch["observations"][:4]
    restored.reset_episode()
    agent.reset_episode()
    np.testing.assert_array_equal(agent.act(obs, obs), restored.act(obs, obs))
    np.testing.assert_array_equal(agent.values(obs, obs), restored.values(obs, obs))
    assert agent.update(batch) == restored.update(batch)  # optimiser state restored too
    wrong = GCIQL((4, 5), 5, ObsNormalizer(np.zeros(5), np.ones(5)))
    with pytest.raises(ValueError, match=r"checkpoint is for observations \(3, 5\)"):
        wrong.load_checkpoint(agent.checkpoint())


def test_predict_sb3_style():
    agent = make(GCIQL)
    obs = {"observation": np.zeros((3, 5), np.float32), "goal": np.ones((3, 5), np.float32)}
    action, state = agent.predict(obs, deterministic=True)
    assert action.shape == (5,) and state is None and np.all(np.abs(action) <= 1)
    with pytest.raises(
        ValueError, match=r"observations of shape \(2, 5\); this agent was built for \(3, 5\)"
    ):
        agent.predict({"observation": np.zeros((1, 2, 5)), "goal": np.zeros((1, 2, 5))})


def test_hecrl_agents_never_imports_hecrl_envs():
    code = (
        "import sys, hecrl_agents.iql, hecrl_agents.networks, hecrl_agents.normalizer\n"
        "print('hecrl_envs' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
