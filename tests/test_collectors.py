"""The scripted collectors: they manipulate cubes, build towers, and are deterministic given seeds."""

import gymnasium as gym
import numpy as np
import pytest

import hecrl_envs  # noqa: F401
from hecrl_envs.cube.collector import PickPlacePushCollector, StackCollector


def run_episode(env, policy, seed, steps, stop=None):
    obs, _ = env.reset(seed=seed)
    policy.reset()
    cubes = env.unwrapped
    start = cubes.cube_positions
    highest = start[:, 2].max()
    actions = []
    for t in range(steps):
        action = policy(obs)
        assert action.shape == (5,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
        actions.append(action)
        obs, *_ = env.step(action)
        highest = max(highest, cubes.cube_positions[:, 2].max())
        if stop is not None and stop(cubes.cube_positions):
            return t, start, highest, actions
    return None, start, highest, actions


def test_ppp_policy_lifts_and_moves_cubes():
    env = gym.make("HECRL/PPP-Cube-3-v0")
    policy = env.unwrapped.scripted_policy(0)
    assert isinstance(policy, PickPlacePushCollector)
    _, start, highest, _ = run_episode(env, policy, seed=0, steps=400)
    assert highest > 0.06  # a cube was lifted clear of the table (resting centre z = 0.02)
    assert np.linalg.norm(env.unwrapped.cube_positions - start, axis=1).max() > 0.05


def test_ppp_policy_mixes_push_and_pick_place():
    env = gym.make("HECRL/PPP-Cube-3-v0")
    policy = env.unwrapped.scripted_policy(1)
    env.reset(seed=1)
    policy.reset()
    tasks = []
    obs = None
    for _ in range(800):
        if not tasks or policy.target is not tasks[-1]:
            tasks.append(policy.target)
        obs, *_ = env.step(policy(obs))
    kinds = [t.task for t in tasks]
    assert "push" in kinds and "pick_place" in kinds


def is_two_tower(positions):
    low, high = positions[np.argsort(positions[:, 2])]
    return abs(high[2] - low[2] - 0.04) < 0.01 and np.linalg.norm(high[:2] - low[:2]) < 0.02


def test_stack_policy_builds_two_towers_for_most_seeds():
    env = gym.make("HECRL/Stack-Cube-2-v0")
    # With two cubes the reference stacks with p ~ U(0, 0.25) after the first sub-task; p_stack = 0.9
    # (its 3-cube setting) makes every episode a tower attempt, which is what this test measures.
    policy = env.unwrapped.scripted_policy(0, p_stack=0.9, first_p_stack=0.9)
    assert isinstance(policy, StackCollector)
    built = [run_episode(env, policy, seed, 500, stop=is_two_tower)[0] is not None for seed in range(5)]
    assert np.mean(built) >= 0.6, built


def test_stack_state_does_not_leak_into_the_next_episode():
    env = gym.make("HECRL/Stack-Cube-3-v0")
    policy = env.unwrapped.scripted_policy(0, p_stack=1.0, first_p_stack=1.0)
    env.reset(seed=0)
    policy.reset()
    for _ in range(30):
        env.step(policy(None))
    assert policy.tower is not None  # mid-tower
    old_levels = policy.tower.levels.copy()
    env.reset(seed=1)
    policy.reset()
    assert policy.tower is not None and policy.tower.steps == 0
    assert not np.allclose(policy.tower.levels, old_levels)  # a new tower, not the old one continued


def test_policy_is_deterministic_given_seeds():
    env = gym.make("HECRL/PPP-Cube-2-v0")
    *_, a1 = run_episode(env, env.unwrapped.scripted_policy(5), seed=3, steps=60)
    *_, a2 = run_episode(env, env.unwrapped.scripted_policy(5), seed=3, steps=60)
    *_, a3 = run_episode(env, env.unwrapped.scripted_policy(6), seed=3, steps=60)
    np.testing.assert_array_equal(np.array(a1), np.array(a2))
    assert not np.array_equal(np.array(a1), np.array(a3))


def test_policy_needs_reset():
    env = gym.make("HECRL/PPP-Cube-1-v0")
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match=r"policy.reset\(\)"):
        env.unwrapped.scripted_policy(0)(None)
