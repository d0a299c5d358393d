"""PPP-Cube / Stack-Cube: spaces, physics constants, determinism, success test, errors."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium_robotics.core import GoalEnv

import hecrl_envs
from hecrl_envs.cube.env import CubeEnv
from hecrl_envs.cube.layout import PALETTE


@pytest.mark.parametrize("obs_type", ["state", "pixels"])
@pytest.mark.parametrize("env_id", hecrl_envs.ENV_IDS)
def test_check_env(env_id, obs_type):
    env = gym.make(env_id, obs_type=obs_type)
    assert isinstance(env.unwrapped, GoalEnv)
    check_env(env.unwrapped, skip_render_check=True)  # GoalEnv's reset checks the goal spaces in it
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_state_layout_and_physics_constants():
    env = CubeEnv(num_cubes=3)
    obs, info = env.reset(seed=3)
    state = obs["observation"]
    assert state.shape == (4, 13) and state.dtype == np.float32
    # Agent row: normalised pinch position, yaw as cos/sin, 3 x opening, one-hot slot 0.
    pinch = env.data.site_xpos[env.model.site("ur5e/robotiq/pinch").id]
    np.testing.assert_allclose(state[0, :3], (pinch - [0.425, 0, 0]) * 10, atol=1e-5)
    np.testing.assert_allclose(state[:, 3] ** 2 + state[:, 4] ** 2, 1.0, atol=1e-5)
    assert state[0, 6] == 1 and state[0, 7:].sum() == 0
    # Cube rows: resting on the table (z' = 0.2), padded zero, colour one-hot at 1 + palette index.
    np.testing.assert_allclose(state[1:, 2], 0.2, atol=2e-3)
    assert np.all(state[1:, 5] == 0)
    for i, colour in enumerate(info["colors"]):
        k = [name for name, _ in PALETTE].index(colour)
        assert state[1 + i, 6 + 1 + k] == 1 and state[1 + i, 6:].sum() == 1
    assert len(set(info["colors"])) == 3
    m = env.model
    assert m.opt.timestep == 0.002 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio == 10
    assert m.body("object_0").mass == pytest.approx(0.512)
    t0 = env.data.time
    env.step(np.zeros(5))
    assert env.data.time - t0 == pytest.approx(0.05)  # 25 substeps of 2 ms


def test_random_slot_identity():
    env = CubeEnv(num_cubes=4, identity="random_slot")
    obs, _ = env.reset(seed=0)
    ids = obs["observation"][:, 6:]
    assert ids.shape == (5, 9)
    assert ids[0, 0] == 1 and np.all(ids.sum(axis=1) == 1)
    assert len(set(np.argmax(ids, axis=1))) == 5
    np.testing.assert_array_equal(obs["goal"][:, 6:], ids)  # the goal carries the same identities
    obs2, *_ = env.step(np.zeros(5))
    np.testing.assert_array_equal(obs2["observation"][:, 6:], ids)  # constant within the episode
    slots = {tuple(np.argmax(env.reset(seed=s)[0]["observation"][:, 6:], axis=1)) for s in range(5)}
    assert len(slots) > 1  # and redrawn across episodes


def test_identity_options_do_not_change_the_physical_episode():
    obs_color, _ = CubeEnv(num_cubes=3).reset(seed=5)
    obs_slot, _ = CubeEnv(num_cubes=3, identity="random_slot").reset(seed=5)
    obs_fixed, _ = CubeEnv(num_cubes=3, random_colors=False).reset(seed=5)
    for other in (obs_slot, obs_fixed):
        np.testing.assert_array_equal(obs_color["desired_goal"], other["desired_goal"])
        np.testing.assert_array_equal(obs_color["achieved_goal"], other["achieved_goal"])
        np.testing.assert_array_equal(obs_color["observation"][:, :6], other["observation"][:, :6])


def test_actions_move_the_effector():
    env = CubeEnv(num_cubes=1)
    env.reset(seed=0)
    start = env.effector_pos
    for _ in range(4):
        env.step(np.array([0.0, 1.0, 0.0, 0.0, 0.0]))
    moved = env.effector_pos - start
    # The position servos lag the 5 cm relative target: about 2 cm per 50 ms step (as in OGBench).
    assert 0.06 < moved[1] < 0.12 and abs(moved[0]) < 0.02 and abs(moved[2]) < 0.02
    for _ in range(10):
        env.step(np.array([0.0, 0.0, 0.0, 0.0, 1.0]))
    assert env.gripper_opening > 0.9  # +1 closes


def rollout(env, seed, steps=200):
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(123).uniform(-1, 1, (steps, 5))
    trace = [obs]
    rewards = []
    for a in actions:
        obs, reward, *_ = env.step(a)
        trace.append(obs)
        rewards.append(reward)
    return trace, rewards


def test_same_seed_same_episode_different_seed_differs():
    env_a, env_b = CubeEnv(num_cubes=3), CubeEnv(num_cubes=3)
    trace_a, rewards_a = rollout(env_a, seed=7)
    trace_b, rewards_b = rollout(env_b, seed=7)
    for oa, ob in zip(trace_a, trace_b, strict=True):
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])
    assert rewards_a == rewards_b
    trace_c, _ = rollout(env_b, seed=8)
    assert not np.array_equal(trace_a[0]["observation"], trace_c[0]["observation"])
    assert not np.array_equal(trace_a[0]["desired_goal"], trace_c[0]["desired_goal"])


def test_goal_observation_matches_desired_goal():
    env = CubeEnv(num_cubes=3)
    obs, _ = env.reset(seed=1)
    goal_cubes = obs["goal"][1:, :3] / 10 + [0.425, 0, 0]
    np.testing.assert_allclose(goal_cubes, obs["desired_goal"].reshape(3, 3), atol=0.01)
    assert CubeEnv(num_cubes=3, goal_observation=False).observation_space.keys() == {
        "observation",
        "achieved_goal",
        "desired_goal",
    }


def teleport(env, positions):
    env._set_cube_poses(positions, np.zeros(len(positions)))
    mujoco.mj_forward(env.model, env.data)


@pytest.mark.parametrize(("num_cubes", "layout"), [(3, "pick_place"), (3, "stack"), (4, "stack_pairs")])
def test_success_test_on_teleported_cubes(num_cubes, layout):
    env = CubeEnv(num_cubes=num_cubes, goal_layout=layout)
    obs, info = env.reset(seed=2)
    assert not info["is_success"]
    goal = obs["desired_goal"].reshape(-1, 3)
    teleport(env, goal)
    obs, reward, terminated, truncated, info = env.step(np.zeros(5))
    assert reward == 0.0 and info["is_success"] and info["success_fraction"] == 1.0
    assert not terminated and not truncated  # success does not end the episode
    assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == 0.0

    off = goal.copy()
    off[-1, 0] += 0.05  # the top / last cube 5 cm off in x
    teleport(env, off)
    obs, reward, _, _, info = env.step(np.zeros(5))
    assert reward == -1.0 and not info["is_success"]
    assert info["success_fraction"] == pytest.approx((num_cubes - 1) / num_cubes)


def test_compute_reward_is_vectorised():
    env = CubeEnv(num_cubes=2)
    desired = np.zeros((4, 6))
    achieved = np.zeros((4, 6))
    achieved[1, 0] = 0.039
    achieved[2, 0] = 0.041
    achieved[3, 3:] = 0.1
    np.testing.assert_array_equal(env.compute_reward(achieved, desired, {}), [0, 0, -1, -1])
    step_env = CubeEnv(num_cubes=2, reward_type="step")
    np.testing.assert_allclose(step_env.compute_reward(achieved, desired, {}), [0, 0, -0.5, -0.5])


def test_terminate_at_goal_option():
    env = CubeEnv(num_cubes=1, terminate_at_goal=True)
    obs, _ = env.reset(seed=0)
    teleport(env, obs["desired_goal"].reshape(1, 3))
    assert env.step(np.zeros(5))[2] is True
    placed = np.concatenate([obs["desired_goal"], obs["desired_goal"] + 0.1]).reshape(2, 3)
    np.testing.assert_array_equal(
        env.compute_terminated(placed, np.repeat(obs["desired_goal"][None], 2, 0)), [True, False]
    )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_cubes": 0}, r"num_cubes=0 must be an integer in 1\.\.6"),
        ({"num_cubes": 7}, r"num_cubes=7 must be an integer in 1\.\.6"),
        ({"obs_type": "rgb"}, r"obs_type='rgb' is not one of \('state', 'pixels'\)"),
        ({"identity": "index"}, r"identity='index' is not one of"),
        ({"goal_layout": "tower"}, r"goal_layout='tower' is not one of"),
        ({"num_cubes": 3, "goal_layout": "stack_pairs"}, r"even num_cubes, got 3"),
        ({"render_quality": "ultra"}, r"render_quality='ultra' is not one of \('fast', 'full'\)"),
    ],
)
def test_bad_constructor_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CubeEnv(**kwargs)


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(4), r"action has shape \(4,\); expected \(5,\)"),
        (np.zeros((1, 5)), r"action has shape \(1, 5\); expected \(5,\)"),
        (np.array([0, np.nan, 0, 0, 0]), r"contains NaN or inf"),
        (np.array([0, 0, 1.5, 0, 0]), r"outside \[-1, 1\]"),
    ],
)
def test_bad_actions(action, message):
    env = gym.make("HECRL/PPP-Cube-1-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_step_before_reset_and_bad_reset_options():
    env = CubeEnv(num_cubes=1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(5))
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"task_id": 3})
    with pytest.raises(ValueError, match=r"goal_positions has shape \(2, 3\); expected \(1, 3\)"):
        env.reset(seed=0, options={"goal_positions": np.zeros((2, 3))})
    with pytest.raises(ValueError, match="NaN or inf"):
        env.reset(seed=0, options={"goal_positions": [[0.4, np.nan, 0.02]]})
    goal = np.array([[0.4, 0.1, 0.02]])
    obs, _ = env.reset(seed=0, options={"goal_positions": goal})
    goal[0, 0] = 9.0  # the env keeps its own copy
    np.testing.assert_array_equal(env.goal_positions, [[0.4, 0.1, 0.02]])
