"""Scene: tasks, success test, button locks, the collector, determinism and errors."""

import json
from collections import Counter

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hecrl_envs  # noqa: F401
from hecrl_envs.scene import tasks
from hecrl_envs.scene.collector import SUBTASK_TYPES
from hecrl_envs.scene.env import LOCKED_DAMPING, UNLOCKED_DAMPING, SceneEnv
from hecrl_envs.scene.oracles import ButtonOracle


@pytest.fixture(scope="module")
def env():
    return SceneEnv()


@pytest.mark.parametrize("mode", ["task", "data_collection"])
@pytest.mark.parametrize("obs_type", ["state", "pixels"])
def test_check_env_and_spaces(obs_type, mode):
    env = gym.make("HECRL/Scene-v0", obs_type=obs_type, mode=mode)
    assert env.spec.max_episode_steps == 1000
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    expected = (6, 13) if obs_type == "state" else (1, 128, 128, 3)
    assert obs["observation"].shape == obs["goal"].shape == expected
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (7,)


def test_side_view_and_two_cubes():
    env = SceneEnv(obs_type="pixels", views=("front", "side"), num_cubes=2)
    obs, _ = env.reset(seed=0, options={"task_id": 3})
    assert obs["observation"].shape == (2, 128, 128, 3)
    assert obs["achieved_goal"].shape == (10,)
    state_env = SceneEnv(num_cubes=2)
    state = state_env.reset(seed=0)[0]["observation"]
    assert state.shape == (7, 13)
    np.testing.assert_array_equal(np.argmax(state[:, 6:], axis=1), np.arange(7))  # one type per entity
    np.testing.assert_array_equal(state[:, 6:].sum(axis=1), 1.0)


def test_state_layout(env):
    obs, info = env.reset(seed=1, options={"task_id": 2})
    s = obs["observation"]
    np.testing.assert_array_equal(np.argmax(s[:, 6:], axis=1), [0, 1, 3, 4, 5, 6])
    np.testing.assert_allclose(s[1, :3], (env.cube_positions[0] - [0.425, 0, 0]) * 10, atol=1e-5)
    np.testing.assert_allclose(s[1, 3] ** 2 + s[1, 4] ** 2, 1.0, atol=1e-5)
    # Task 2 starts with drawer and window open and both locked.
    assert s[2, 3] == pytest.approx(env.drawer_position / -0.16) and s[2, 3] > 0.9 and s[2, 4] == 0
    assert s[3, 3] == pytest.approx(env.window_position / 0.2) and s[3, 3] > 0.9 and s[3, 4] == 0
    assert s[4, 3] == 0 and s[5, 3] == 0  # buttons: locked (state 0), not pressed
    handle, _ = env.handle("drawer")
    np.testing.assert_allclose(s[2, :3], (handle - [0.425, 0, 0]) * 10, atol=1e-5)
    assert info["task_name"] == "task2_unlock_and_lock"


def test_determinism_under_seed_and_task():
    a, b = SceneEnv(), SceneEnv()
    for task_id in (None, 3):
        options = None if task_id is None else {"task_id": task_id}
        oa, ia = a.reset(seed=7, options=options)
        ob, ib = b.reset(seed=7, options=options)
        assert ia["task_id"] == ib["task_id"]
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])
        actions = np.random.default_rng(0).uniform(-1, 1, (20, 5))
        for action in actions:
            oa, *_ = a.step(action)
            ob, *_ = b.step(action)
        np.testing.assert_array_equal(oa["observation"], ob["observation"])
    # Without a task id the task comes from the env's generator: the seed decides it, and seeds vary it.
    drawn = {a.reset(seed=s)[1]["task_id"] for s in range(30)}
    assert drawn == set(tasks.TASK_IDS)
    state = np.random.get_state()  # noqa: NPY002 (the legacy global generator must stay untouched)
    a.reset(seed=3)
    assert np.all(np.random.get_state()[1] == state[1])  # noqa: NPY002


@pytest.mark.parametrize("task_id", tasks.TASK_IDS)
def test_task_goal_gives_success_and_start_does_not(env, task_id):
    obs, info = env.reset(seed=task_id, options={"task_id": task_id})
    assert not info["is_success"] and info["success_fraction"] < 1
    assert not info["subtask_progress"]
    task = tasks.task(task_id)
    np.testing.assert_allclose(obs["desired_goal"], task.goal.vector())
    np.testing.assert_allclose(obs["achieved_goal"][:3], task.init.cubes[0], atol=0.011)
    assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"]) == -1.0
    # Put the simulator in the goal configuration and let it settle for a step.
    env._set_configuration(task.goal, np.zeros(1))
    obs, reward, _, _, info = env.step(np.zeros(5))
    assert info["is_success"] and info["success_fraction"] == 1.0 and reward == 0.0
    assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"]) == 0.0
    if task_id in (4, 5):  # the goal cube sits in the open drawer, in view
        assert env.cube_in_drawer(obs["achieved_goal"][:3]) and env.drawer_position < -0.12


def test_compute_reward_vectorised_and_components(env):
    obs, _ = env.reset(seed=0, options={"task_id": 1})
    goal = obs["desired_goal"]
    batch = np.repeat(goal[None], 5, axis=0)
    batch[1, 0] += 0.05  # cube 5 cm off
    batch[2, 3] += 0.05  # drawer off
    batch[3, 4] -= 0.05  # window off
    batch[4, 5] = 1 - batch[4, 5]  # a button in the other state
    np.testing.assert_array_equal(env.compute_reward(batch, goal[None]), [0, -1, -1, -1, -1])
    step_env = SceneEnv(reward_type="step")
    np.testing.assert_allclose(step_env.compute_reward(batch, goal[None]), [0, -0.2, -0.2, -0.2, -0.2])
    with pytest.raises(ValueError, match="7 entries"):
        env.compute_reward(np.zeros(6), goal)


def test_subtask_chains_count_in_order():
    goal = tasks.task(2).goal.vector()
    tracker = tasks.SubtaskTracker(tasks.task(2).chains, goal, 1)
    start = tasks.task(2).init.vector()  # drawer/window open, both locked
    tracker.update(start)
    assert tracker.progress == 0  # "lock" holds already but comes after unlock and close
    unlocked = start.copy()
    unlocked[5] = 1  # unlock the drawer
    tracker.update(unlocked)
    closed = unlocked.copy()
    closed[3] = 0.0
    tracker.update(closed)
    assert tracker.done["unlock_drawer"] and tracker.done["close_drawer"] and not tracker.done["lock_drawer"]
    locked = closed.copy()
    locked[5] = 0
    tracker.update(locked)
    assert tracker.progress == pytest.approx(3 / 6)


def _drawer_travel(env, unlocked: bool, force: float = 5.0, steps: int = 10) -> float:
    env.reset(seed=0, options={"task_id": 1 if unlocked else 4})  # closed drawer, unlocked / locked
    assert env.model.dof_damping[env._drawer_dof] == (UNLOCKED_DAMPING if unlocked else LOCKED_DAMPING)
    start = env.drawer_position
    env.data.qfrc_applied[env._drawer_dof] = -force  # pull toward open (-0.16)
    for _ in range(steps):
        env.step(np.zeros(5))
    env.data.qfrc_applied[:] = 0.0
    return abs(env.drawer_position - start)


def test_locked_drawer_does_not_open(env):
    assert _drawer_travel(env, unlocked=True) > 0.05
    assert _drawer_travel(env, unlocked=False) < 1e-3


def test_locked_window_does_not_open(env):
    travel = {}
    for unlocked, task_id in ((True, 1), (False, 4)):  # closed window, unlocked / locked
        env.reset(seed=0, options={"task_id": task_id})
        start = env.window_position
        env.data.qfrc_applied[env._window_dof] = 5.0  # push toward open (0.2)
        for _ in range(10):
            env.step(np.zeros(5))
        env.data.qfrc_applied[:] = 0.0
        travel[unlocked] = abs(env.window_position - start)
    assert travel[True] > 0.05 and travel[False] < 1e-3


def test_pressing_a_button_toggles_its_lock():
    env = SceneEnv(obs_type="pixels")
    env.reset(seed=0, options={"task_id": 4})  # both locked
    before = env.render_views()[0]
    oracle = ButtonOracle(np.random.default_rng(0), env.arm_sampling_bounds)
    oracle.reset()
    for _ in range(100):
        env.step(
            oracle.act(env.effector_pos, env.effector_yaw, env.button_top(0), bool(env.button_states[0]))
        )
        if env.button_states[0]:
            break
    assert env.button_states.tolist() == [1, 0]  # button 0 unlocked the drawer, button 1 untouched
    assert env._state()[2, 4] == 1 and env._state()[3, 4] == 0  # the drawer row says unlocked
    assert env.model.dof_damping[env._drawer_dof] == UNLOCKED_DAMPING
    assert env.model.dof_damping[env._window_dof] == LOCKED_DAMPING
    # Driving the joint past the threshold from above toggles it back; staying down does not toggle again.
    env._update_buttons(previous=np.array([-0.019, 0.0]))
    assert env.button_states[0] == 0
    env._update_buttons(previous=np.array([-0.021, 0.0]))
    assert env.button_states[0] == 0
    env._update_buttons(previous=np.array([-0.019, 0.0]))
    assert env.button_states[0] == 1
    # The picture shows the lock colours, also through the fast render model: at a fixed state, locking the
    # window turns its button (a geom colour) and its handle (a material colour) red.
    del before
    env.button_states[:] = (1, 1)
    env._apply_button_states()
    unlocked = env.render_views()[0].astype(int)
    env.button_states[1] = 0
    env._apply_button_states()
    locked = env.render_views()[0].astype(int)
    changed = np.abs(locked - unlocked).sum(axis=-1) > 30
    redder = (locked[..., 0] - locked[..., 1:].mean(axis=-1))[changed]
    assert changed.sum() > 20 and np.median(redder) > 100
    env.model.mat_rgba[env._handle_materials[1]] = (0.9, 0.9, 0.9, 1)  # the handle's colour is a material's
    assert np.abs(env.render_views()[0].astype(int) - locked).sum(axis=-1).astype(bool).sum() > 10


@pytest.mark.slow  # up to 12 episodes of 1000 steps (about 1.5 min on 2 cores)
def test_collector_does_every_subtask_type():
    env = gym.make("HECRL/Scene-v0", mode="data_collection", max_episode_steps=1000)
    completed = Counter()
    for episode in range(12):
        obs, _ = env.reset(seed=episode)
        policy = env.unwrapped.scripted_policy(episode)
        policy.reset()
        for _ in range(1000):
            obs, *_ = env.step(policy(obs))
        completed += policy.stats["completed"]
        if all(completed[kind] for kind in SUBTASK_TYPES):
            break
    assert all(completed[kind] for kind in SUBTASK_TYPES), completed


def test_collector_is_deterministic_and_checks_health():
    env = SceneEnv(mode="data_collection")
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        policy = env.scripted_policy(11)
        policy.reset()
        actions = []
        for _ in range(50):
            actions.append(policy(obs))
            obs, *_ = env.step(actions[-1])
        runs.append(np.array(actions))
    np.testing.assert_array_equal(runs[0], runs[1])
    ok = np.array([[0.35, 0.0, 0.02, 0, 0, 0, 0]] * 3)
    assert policy.episode_ok({"observations/achieved_goal": ok})
    out = ok.copy()
    out[1, 1] = 0.3  # through the window
    assert not policy.episode_ok({"observations/achieved_goal": out})
    behind = ok.copy()
    behind[1, 1:3] = [-0.31, 0.02]  # behind the drawer, on the floor
    assert not policy.episode_ok({"observations/achieved_goal": behind})
    in_band = ok.copy()
    in_band[1, 1:3] = [-0.31, 0.066]
    assert policy.episode_ok({"observations/achieved_goal": in_band})
    nudged = ok.copy()  # a cube in the open drawer, lifted above the band by the gripper
    nudged[:, 3] = -0.16
    nudged[1, :3] = [0.388, -0.322, 0.091]
    assert policy.episode_ok({"observations/achieved_goal": nudged})
    nudged[1, 1] = -0.55  # behind the drawer box: lost
    assert not policy.episode_ok({"observations/achieved_goal": nudged})


@pytest.mark.parametrize("task_id", [0, 6, "3", True, 2.0])
def test_bad_task_id(env, task_id):
    with pytest.raises(ValueError, match="task_id"):
        env.reset(options={"task_id": task_id})


def test_bad_options_and_arguments(env):
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"task": 1})
    with pytest.raises(ValueError, match="num_cubes"):
        SceneEnv(num_cubes=3)
    with pytest.raises(ValueError, match="views"):
        SceneEnv(views=("top",))
    with pytest.raises(ValueError, match="mode"):
        SceneEnv(mode="eval")
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        env.reset(seed=0)
        env.step(np.full(5, 2.0))


def test_hecrl_collect_uses_collection_mode_and_retries_unhealthy_episodes(tmp_path, monkeypatch):
    from hecrl_data.collect import CollectConfig, collect
    from hecrl_envs.scene.collector import SceneCollector

    verdicts = iter([False, True, True])  # the first try of the first episode is rejected
    monkeypatch.setattr(SceneCollector, "episode_ok", lambda self, arrays: next(verdicts))
    config = CollectConfig(
        env="HECRL/Scene-v0", episodes=2, out=tmp_path / "scene", episode_length=15, val_fraction=0
    )
    dataset = collect(config)
    meta = dataset.metadata
    assert meta["env_kwargs"] == {"obs_type": "state", "mode": "data_collection"}
    assert meta["rejected_episodes"] == 1 and meta["collector"]["name"] == "SceneCollector"
    episode = dataset.episode(0)
    assert episode["observations/observation"].shape == (16, 6, 13)
    assert episode["observations/achieved_goal"].shape == (16, 7)
    # Offline relabelling through the gym interface alone: reward of reaching a later configuration.
    monkeypatch.undo()
    assert dataset.make_env().unwrapped.scripted_policy(0).episode_ok(episode)  # the real check passes
    env = dataset.make_env()
    achieved = episode["observations/achieved_goal"]
    assert env.unwrapped.compute_reward(achieved[1:], achieved[-1:])[-1] == 0.0


def test_subtask_progress_through_steps_and_respawn(env):
    env.reset(seed=0, options={"task_id": 1})  # open drawer | open window
    env.data.qpos[env._drawer_qpos] = -0.16
    _, _, _, _, info = env.step(np.zeros(5))
    assert info["subtasks"] == {"open_drawer": True, "open_window": False}
    assert info["subtask_progress"] == 0.5
    env.data.qpos[env._drawer_qpos] = 0.0  # closing it again keeps the credit
    _, _, _, _, info = env.step(np.zeros(5))
    assert info["subtask_progress"] == 0.5 and not info["is_success"]
    # A cube thrown far out of the workspace (a numerical blow-up) is put back on the table in task mode.
    env.data.qpos[env._cube_qpos[0] : env._cube_qpos[0] + 3] = [1.0, 0.0, 0.02]
    _, _, _, _, info = env.step(np.zeros(5))
    assert info.get("respawned")
    low, high = tasks.OBJECT_BOUNDS
    assert np.all(low <= env.cube_positions[0, :2]) and np.all(env.cube_positions[0, :2] <= high)


def test_hecrl_eval_runs_the_five_tasks_in_task_mode(tmp_path):
    """A dataset records mode=data_collection; evaluation still cycles the five tasks in task mode."""
    from hecrl_agents.config import EvalConfig
    from hecrl_agents.evaluate import evaluate

    class StandStill:
        def reset_episode(self, rows=None, episodes=None):
            pass

        def act(self, observation, goal, rows=None):
            return np.zeros((len(observation), 5), dtype=np.float32)

    config = EvalConfig(episodes=6, max_steps=3, videos=0)
    kwargs = {"obs_type": "state", "mode": "data_collection"}
    metrics = evaluate(StandStill(), "hecrl_envs:HECRL/Scene-v0", kwargs, config, out=tmp_path)
    episodes = json.loads((tmp_path / "metrics.json").read_text())["episodes"]
    assert [e["task_id"] for e in episodes] == [1, 2, 3, 4, 5, 1]
    assert {f"success_task_{k}" for k in range(1, 6)} <= set(metrics) and metrics["episodes"] == 6
    assert metrics["success"] == 0.0 and 0.0 <= metrics["subtask_progress"] <= 1.0
