"""Push-Tetris: API, determinism, coverage and success, quasi-static pushing, exact colours, errors."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hecrl_envs  # noqa: F401
from hecrl_envs.tetris.collector import ConstrainedRandomPolicy
from hecrl_envs.tetris.env import PushTetrisEnv, coverage, rasterise
from hecrl_envs.tetris.shapes import NAMES, SHAPES, world_polygons


@pytest.mark.parametrize("n", range(1, 8))
def test_check_env_both_modalities(n):
    for obs_type in ("state", "pixels"):
        env = gym.make(f"HECRL/Push-Tetris-{n}-v0", obs_type=obs_type)
        check_env(env.unwrapped, skip_render_check=True)
        obs, _ = env.reset(seed=0)
        expected = (1 + n, 11) if obs_type == "state" else (1, 128, 128, 3)
        assert obs["observation"].shape == expected and obs["goal"].shape == expected
        assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (4 * n,)  # x, y, theta, type


def test_registered_limits():
    limits = [gym.spec(f"HECRL/Push-Tetris-{n}-v0").max_episode_steps for n in range(1, 8)]
    assert limits == [500, 800, 1000, 1200, 1500, 2000, 2000]


def _rollout(seed, steps=30):
    env = PushTetrisEnv(3)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs["observation"], obs["goal"]]
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, 2))
        out.append(obs["observation"])
    return np.stack([o for o in out])


def test_seed_determines_the_episode():
    np.testing.assert_array_equal(_rollout(3), _rollout(3))
    assert not np.array_equal(_rollout(3), _rollout(4))


def test_goal_state_covers_and_rotation_breaks_it():
    env = PushTetrisEnv(3, object_types=("L", "O", "T"))
    env.reset(seed=1)
    env._set_state(env.goal_agent, env.goal_poses)
    obs = env._obs()
    assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"]) == 0.0
    info = env._info(moved=False)
    assert info["is_success"] and np.allclose(info["coverage"], 1.0) and info["chamfer"] == 0.0
    goal = env.goal_poses.copy()
    for j, shape in enumerate(env.shapes):
        turned = goal.copy()
        turned[j, 2] += np.pi / 2
        cov = coverage(env._goal_vector(turned), env._goal_vector(goal))[j]
        if shape.name == "O":
            assert cov > 0.97  # a square turned 90 degrees is itself
        else:
            assert cov < 0.85, (shape.name, cov)
    # vectorised over a batch of goal-vector pairs
    moved = goal.copy()
    moved[:, :2] += 40.0
    batch = np.stack([env._goal_vector(goal), env._goal_vector(moved)])
    np.testing.assert_array_equal(env.compute_reward(batch, env._goal_vector(goal)), [0.0, -1.0])


def test_compute_reward_needs_no_env_state():
    """A dataset relabels rewards on a fresh env whose own block types differ: same answers."""
    env = PushTetrisEnv(3)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    achieved = np.stack([env._goal_vector(env.goal_poses + rng.normal(0, 8, (3, 3))) for _ in range(16)])
    desired = env._goal_vector(env.goal_poses)
    other = PushTetrisEnv(3)
    other.reset(seed=7)
    assert [s.name for s in other.shapes] != [s.name for s in env.shapes]
    np.testing.assert_array_equal(
        other.compute_reward(achieved, desired), env.compute_reward(achieved, desired)
    )


def test_masks_agree_with_pymunk_geometry():
    env = PushTetrisEnv(7)
    env.reset(seed=2)
    for body, shape, pose in zip(env.blocks, env.shapes, env.block_poses, strict=True):
        mask = rasterise(shape, pose)
        rows, cols = np.nonzero(mask)
        for r, c in zip(rows[::7], cols[::7], strict=True):  # pixel centres, in world px (y down)
            world = ((c + 0.5) * 4, (r + 0.5) * 4)
            assert any(s.point_query(world).distance <= 0.5 for s in body.shapes)
        outside = np.argwhere(~mask)[::97]
        for r, c in outside:
            world = ((c + 0.5) * 4, (r + 0.5) * 4)
            assert all(s.point_query(world).distance >= -0.5 for s in body.shapes)


def _single(name, block_xy, agent_xy, angle=0.0):
    env = PushTetrisEnv(1, object_types=(name,))
    env.reset(seed=0)
    env._set_state(np.array(agent_xy, float), np.array([[*block_xy, angle]], float))
    return env


def test_a_straight_push_moves_the_block_forward_and_walls_stop_it():
    env = _single("O", (250, 256), (180, 256))
    start = env.block_poses[0].copy()
    for _ in range(5):
        env.step(np.array([0.5, 0.0]))
    moved = env.block_poses[0] - start
    assert moved[0] > 20 and abs(moved[1]) < 2 and abs(moved[2]) < 0.05
    for _ in range(60):  # keep pushing into the right wall
        env.step(np.array([1.0, 0.0]))
    vertices = np.concatenate(world_polygons(env.shapes[0], env.block_poses[0]))
    assert vertices[:, 0].max() <= 506 + 1.0 and env.block_poses[0, 0] > 400


def test_blocks_never_move_without_contact():
    env = _single("T", (380, 380), (100, 100), angle=0.7)
    start = env.block_poses.copy()
    rng = np.random.default_rng(0)
    for _ in range(30):  # the pusher wanders in the far corner
        target = rng.uniform(60, 160, 2)
        env.step(np.clip((target - env.agent_position) / 100, -1, 1))
    np.testing.assert_allclose(env.block_poses, start, atol=1e-9)
    env = _single("I", (256, 256), (226, 256))  # touching, then pushed once, then left alone
    env.step(np.array([0.3, 0.0]))
    for _ in range(5):
        env.step(np.array([-0.5, 0.0]))  # back away (the pusher's momentum may push a little more first)
    assert np.linalg.norm(env.agent_position - env.block_poses[0, :2]) > 100
    left_alone = env.block_poses.copy()
    for _ in range(10):
        env.step(np.zeros(2))  # no contact: no drift, no spin
    np.testing.assert_allclose(env.block_poses, left_alone, atol=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_rendered_colour_is_exact_and_masks_match_the_polygon_area(name):
    env = _single(name, (256, 256), (60, 60), angle=0.3)
    image = env.render_image()
    color = np.array(SHAPES[name].color)
    mask = np.all(image == color, axis=-1)
    area = SHAPES[name].area() * (128 / 512) ** 2  # 225 px at 128 x 128
    assert abs(mask.sum() - area) / area < 0.05, (mask.sum(), area)
    assert np.array_equal(mask, rasterise(SHAPES[name], env.block_poses[0]))
    colours = {tuple(c) for c in image.reshape(-1, 3)}
    assert colours <= {tuple(color), (255, 255, 255), (0, 0, 0), (211, 211, 211)}  # flat: no blending


def test_collector_pushes_blocks_and_is_reproducible():
    def run(seed):
        env = gym.make("HECRL/Push-Tetris-3-v0")
        obs, _ = env.reset(seed=seed)
        policy = env.unwrapped.scripted_policy(seed)
        policy.reset()
        moved, poses = 0, []
        for _ in range(200):
            obs, _, _, _, info = env.step(policy(obs))
            moved += info["was_agent_object_interaction"]
            poses.append(obs["achieved_goal"])
        return moved / 200, np.array(poses)

    rate, poses = run(0)
    assert 0.05 < rate < 0.8
    np.testing.assert_array_equal(poses, run(0)[1])


def test_collector_rule_is_the_references():
    # Far from the target block every proposal lands outside the +-100 px box and is clipped to its
    # nearest corner: the pusher heads straight for the block at full speed.
    policy = ConstrainedRandomPolicy(_single("O", (400, 400), (100, 100)), 0)
    for _ in range(5):
        np.testing.assert_array_equal(policy(), [1.0, 1.0])
    # Inside the box the proposal stands: the action is the uniform draw itself (a random walk).
    env = _single("O", (250, 250), (256, 256))
    policy, twin = ConstrainedRandomPolicy(env, 7), np.random.default_rng(7)
    twin.integers(1)  # the target draw at reset
    for _ in range(5):
        draw = twin.uniform(-1.0, 1.0, 2)
        if np.all(np.abs(env.agent_position + 100 * draw - env.block_poses[0, :2]) <= 100):
            np.testing.assert_allclose(policy(), draw, atol=1e-6)
        else:
            policy()
    # The target block is redrawn every 100 steps: after steps 100, 200 and 300, never in between.
    env = PushTetrisEnv(3)
    env.reset(seed=0)
    changes = set()
    for seed in range(6):
        policy = ConstrainedRandomPolicy(env, seed)
        targets = []
        for _ in range(400):
            policy()
            targets.append(policy.target)
        changes |= {t for t in range(1, 400) if targets[t] != targets[t - 1]}
    assert changes == {100, 200, 300}


def test_bad_input_is_refused_clearly():
    for n in (0, 8):
        with pytest.raises(ValueError, match=rf"num_objects={n} must be an integer in 1..7"):
            PushTetrisEnv(n)
    with pytest.raises(ValueError, match=r"unknown block types \['Q'\]"):
        PushTetrisEnv(1, object_types=("Q",))
    env = PushTetrisEnv(2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="outside"):
        env.step(np.array([2.0, 0.0]))
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"task_id": 1})


def test_chamfer_equals_the_brute_force_definition():
    from hecrl_envs.tetris.env import chamfer, distance_to

    rng = np.random.default_rng(0)
    shapes = [SHAPES[n] for n in ("S", "J", "T")]
    now = [rasterise(s, np.array([*rng.uniform(80, 430, 2), rng.uniform(0, 6)])) for s in shapes]
    goal = [rasterise(s, np.array([*rng.uniform(80, 430, 2), rng.uniform(0, 6)])) for s in shapes]
    brute = []
    for a, b in zip(now, goal, strict=True):
        pa, pb = np.argwhere(a), np.argwhere(b)
        d = np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1))
        brute.append((d.min(axis=1).mean() + d.min(axis=0).mean()) / 2)
    got = chamfer(now, [distance_to(g) for g in goal], goal)
    assert got == pytest.approx(np.mean(brute) / 41, rel=1e-5)
    empty = [np.zeros_like(now[0])] + now[1:]
    assert chamfer(empty, [distance_to(g) for g in goal], goal) > got


def test_drawn_polygons_are_the_physics_polygons():
    env = PushTetrisEnv(7)
    env.reset(seed=5)
    for body, shape, pose in zip(env.blocks, env.shapes, env.block_poses, strict=True):
        physics = [
            {tuple(np.round(body.local_to_world(v), 6)) for v in s.get_vertices()} for s in body.shapes
        ]
        drawn = [{tuple(np.round(v, 6)) for v in polygon} for polygon in world_polygons(shape, pose)]
        assert sorted(map(sorted, physics)) == sorted(map(sorted, drawn))
