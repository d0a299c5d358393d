"""Every HECRL env is a gymnasium-robotics GoalEnv: its reset-time space check runs, compute_* agree with
step, and SB3's HER relabels a cube env (without the ``goal`` key) through ``compute_reward``.
(test_cube_env.py's check_env test also asserts the GoalEnv base for every registered ID.)"""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium_robotics.core import GoalEnv

import hecrl_envs  # noqa: F401
from hecrl_envs.cube.env import CubeEnv
from hecrl_envs.scene.env import SceneEnv
from hecrl_envs.tetris.env import PushTetrisEnv

FAMILIES = {
    "PPP-Cube": (CubeEnv, {"num_cubes": 2}),
    "Stack-Cube": (CubeEnv, {"num_cubes": 2, "goal_layout": "stack"}),
    "Scene": (SceneEnv, {}),
    "Push-Tetris": (PushTetrisEnv, {"num_objects": 2}),
}


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_is_a_goal_env(family):
    cls, kwargs = FAMILIES[family]
    env = cls(**kwargs)
    assert isinstance(env, GoalEnv)
    assert set(env.observation_space.spaces) == {"observation", "goal", "achieved_goal", "desired_goal"}


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("broken", ["no_desired_goal", "not_a_dict"])
def test_goal_env_reset_check_runs_on_every_family(family, broken):
    cls, kwargs = FAMILIES[family]

    class Broken(cls):
        def __init__(self):
            super().__init__(**kwargs)
            if broken == "no_desired_goal":
                entries = dict(self.observation_space.spaces)
                del entries["desired_goal"]
                self.observation_space = spaces.Dict(entries)
            else:
                self.observation_space = self.observation_space["observation"]

    message = '"desired_goal" key' if broken == "no_desired_goal" else "observation space of type"
    with pytest.raises(gym.error.Error, match=message):
        Broken().reset(seed=0)
    cls(**kwargs).reset(seed=0)  # the unbroken env passes the same check


@pytest.mark.parametrize("family", FAMILIES)
def test_compute_methods_agree_with_step_and_are_vectorised(family):
    cls, kwargs = FAMILIES[family]
    env = cls(**kwargs, terminate_at_goal=True) if cls is not PushTetrisEnv else cls(**kwargs)
    obs, _ = env.reset(seed=1)
    achieved, desired = obs["achieved_goal"], obs["desired_goal"]
    batch_a = np.stack([achieved, desired, achieved])  # row 1: at the goal
    batch_d = np.stack([desired, desired, desired])
    assert env.compute_reward(batch_a, batch_d, None).shape == (3,)
    assert env.compute_reward(batch_a, batch_d, None)[1] == 0.0
    terminated = env.compute_terminated(batch_a, batch_d, None)
    truncated = env.compute_truncated(batch_a, batch_d, None)
    assert terminated.shape == truncated.shape == (3,) and not truncated.any()
    assert terminated[1] == (cls is not PushTetrisEnv)  # Push-Tetris never terminates at the goal
    for _ in range(3):
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
        a, d = obs["achieved_goal"], obs["desired_goal"]
        assert reward == env.compute_reward(a, d, info)
        assert term == env.compute_terminated(a, d, info)
        assert trunc == env.compute_truncated(a, d, info)


def test_stable_baselines3_her_relabels_a_cube_env_without_the_goal_key():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv(
        [lambda: gym.make("HECRL/PPP-Cube-1-v0", goal_observation=False, max_episode_steps=25)]
    )
    assert set(venv.observation_space.spaces) == {"observation", "achieved_goal", "desired_goal"}
    buffer = HerReplayBuffer(
        200, venv.observation_space, venv.action_space, venv, device="cpu", n_sampled_goal=4
    )
    venv.seed(0)
    venv.action_space.seed(0)
    obs = venv.reset()
    episode_goals = {tuple(obs["desired_goal"][0])}
    for _ in range(50):  # two full episodes (the VecEnv resets itself)
        action = np.array([venv.action_space.sample()])
        next_obs, reward, done, infos = venv.step(action)
        stored_next = infos[0]["terminal_observation"] if done[0] else {k: v[0] for k, v in next_obs.items()}
        buffer.add(obs, {k: v[None] for k, v in stored_next.items()}, action, reward, done, infos)
        obs = next_obs
        episode_goals.add(tuple(obs["desired_goal"][0]))
    batch = buffer.sample(256)
    desired = batch.observations["desired_goal"].numpy()
    next_achieved = batch.next_observations["achieved_goal"].numpy()
    rewards = batch.rewards.numpy()[:, 0]
    env = venv.envs[0].unwrapped
    np.testing.assert_allclose(rewards, env.compute_reward(next_achieved, desired, None), atol=1e-6)
    relabelled = np.array([tuple(g) not in episode_goals for g in desired.astype(np.float64)])
    assert 0.5 < relabelled.mean() < 1.0  # n_sampled_goal=4: 80% of a batch gets a future achieved goal
    assert (rewards[relabelled] == 0.0).any()  # a goal the episode reached is a success


def test_importing_the_envs_prints_no_third_party_notice():
    import subprocess
    import sys

    code = "import gymnasium as gym, hecrl_envs; gym.make('HECRL/PPP-Cube-1-v0').reset(seed=0)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "Adroit" not in done.stderr, done.stderr
