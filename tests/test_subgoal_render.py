"""CubeEnv.render_subgoal: translucent subgoal ghosts drawn into the picture, never into the physics."""

import colorsys
import sys

import mujoco
import numpy as np
import pytest

from hecrl_envs.cube import layout
from hecrl_envs.cube.env import CubeEnv, match_rows
from hecrl_envs.ur5e.base_env import HOME_QPOS, POS_SCALE
from hecrl_envs.ur5e.rendering import project_to_pixel

SIZE = 128
CAMERAS = ("front_pixels", "side_pixels")


@pytest.fixture(scope="module")
def env():
    env = CubeEnv(num_cubes=3, image_size=SIZE, render_mode="rgb_array")
    env.reset(seed=0)
    env.data.qpos[:6] = HOME_QPOS  # the arm up and out of the way: no cube hidden behind it
    mujoco.mj_forward(env.model, env.data)
    yield env
    env.close()


def hue(rgb) -> float:
    return colorsys.rgb_to_hsv(*(np.clip(np.asarray(rgb, dtype=float), 0, 255) / 255))[0]


def hue_distance(a: float, b: float) -> float:
    d = abs(a - b) % 1.0
    return min(d, 1.0 - d)


PALETTE_HUES = [hue(255 * np.array(rgba[:3])) for _, rgba in layout.PALETTE]


def free_offset(env, i: int) -> np.ndarray:
    """A 10 cm move of cube i in x or y that stays on the table and clear of the other cubes."""
    positions = env.cube_positions
    for offset in ([0, 0.1, 0], [0, -0.1, 0], [0.1, 0, 0], [-0.1, 0, 0]):
        target = positions[i] + offset
        others = np.delete(positions, i, axis=0)
        inside = np.all(target[:2] > layout.OBJECT_SAMPLING_BOUNDS[0] - 0.05) and np.all(
            target[:2] < layout.OBJECT_SAMPLING_BOUNDS[1] + 0.05
        )
        if inside and np.all(np.linalg.norm(others[:, :2] - target[:2], axis=1) > 0.08):
            return np.array(offset)
    raise AssertionError(f"no free 10 cm move for cube {i}")


def test_own_state_barely_changes_the_image_and_a_moved_cube_appears_in_its_colour(env):
    state = env._state()
    base = env.render_views()
    same = env.render_subgoal(state)
    assert same.shape == base.shape == (2, SIZE, SIZE, 3) and same.dtype == np.uint8
    assert np.abs(same.astype(int) - base).mean() < 2.0  # the ghosts lie on the real cubes and gripper

    for i in range(env.num_cubes):
        offset = free_offset(env, i)
        subgoal = state.copy()
        subgoal[1 + i, :3] += offset * POS_SCALE
        moved = env.render_subgoal(subgoal)
        top = env.cube_positions[i] + offset + [0, 0, 0.5 * layout.CUBE_HALF_SIZE]
        for v, camera in enumerate(CAMERAS):
            row, col = project_to_pixel(env.model, env.data, camera, top, SIZE, SIZE)
            window = np.s_[v, int(row) - 1 : int(row) + 2, int(col) - 1 : int(col) + 2]
            after, before = moved[window].reshape(-1, 3).astype(float), base[window].reshape(-1, 3)
            assert np.abs(after - before).sum(axis=1).mean() > 20, f"cube {i} ghost not seen in {camera}"
            # The lit ghost's hue is nearest its cube's palette colour (over a table of low saturation).
            seen = hue(np.median(after, axis=0))
            nearest = int(np.argmin([hue_distance(seen, h) for h in PALETTE_HUES]))
            assert nearest == env.colors[i], f"cube {i} ghost has hue {seen:.3f} in {camera}"
        # Away from both the old and new positions of the cube, nothing changes.
        assert np.abs(moved.astype(int) - same).mean() < 2.0


def test_row_order_and_identity_noise_do_not_change_the_picture(env):
    state = env._state()
    state[2, :3] += [0.8, -0.5, 0.0]
    reference = env.render_subgoal(state)
    for perm in ([0, 2, 3, 1], [0, 3, 1, 2], [2, 0, 3, 1]):  # the last one moves the agent row too
        np.testing.assert_array_equal(env.render_subgoal(state[perm]), reference)
    noisy = state.copy()
    noisy[:, 6:] += np.random.default_rng(0).normal(0, 0.1, noisy[:, 6:].shape)
    np.testing.assert_array_equal(env.render_subgoal(noisy[[0, 3, 2, 1]]), reference)
    np.testing.assert_array_equal(env.render_subgoal(state, views=[1])[0], reference[1])


def test_random_slot_identities_are_matched_too():
    env = CubeEnv(num_cubes=2, identity="random_slot", image_size=SIZE, render_mode="rgb_array")
    env.reset(seed=3)
    state = env._state()
    state[1, :3] += [1.0, 0.0, 0.0]
    np.testing.assert_array_equal(env.render_subgoal(state[[0, 2, 1]], [0]), env.render_subgoal(state, [0]))
    env.close()


def test_physics_is_untouched(env):
    before = [
        env.data.qpos.copy(),
        env.data.qvel.copy(),
        env.data.mocap_pos.copy(),
        env.model.geom_rgba.copy(),
    ]
    plain = env.render_views()
    subgoal = env._state()
    subgoal[1:, 1] += 1.0
    env.render_subgoal(subgoal)
    after = [env.data.qpos, env.data.qvel, env.data.mocap_pos, env.model.geom_rgba]
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(env.render_views(), plain)  # no ghost left behind in later frames


def test_bad_subgoals_are_refused(env):
    state = env._state()
    for bad in (state[1:], state[:, :-1], state.ravel(), state[None], np.zeros((4, 4, 13))):
        with pytest.raises(ValueError, match=r"expected \(4, 13\)"):
            env.render_subgoal(bad)
    for value in (np.nan, np.inf):
        broken = state.copy()
        broken[2, 1] = value
        with pytest.raises(ValueError, match="NaN or inf"):
            env.render_subgoal(broken)
    with pytest.raises(ValueError, match="not numeric"):
        env.render_subgoal(np.full(state.shape, "a"))


def test_exhaustive_matching_agrees_with_scipy(monkeypatch):
    costs = np.random.default_rng(1).random((5, 7, 7))
    hungarian = [match_rows(c) for c in costs]
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)  # makes `from scipy.optimize import` fail
    for cost, expected in zip(costs, hungarian, strict=True):
        np.testing.assert_array_equal(match_rows(cost), expected)
