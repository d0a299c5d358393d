"""Pixel observations: non-trivial images, distinct views, cube colours where the cubes are."""

import mujoco
import numpy as np
import pytest

from hecrl_envs.cube.env import CubeEnv
from hecrl_envs.cube.layout import PALETTE
from hecrl_envs.ur5e.rendering import project_to_pixel


def chroma(rgb):
    rgb = np.asarray(rgb, dtype=float)
    return rgb / (rgb.sum(axis=-1, keepdims=True) + 1e-6)


@pytest.fixture(scope="module")
def pixel_env():
    return CubeEnv(num_cubes=3, obs_type="pixels")


def test_images_are_not_constant_and_views_differ(pixel_env):
    obs, _ = pixel_env.reset(seed=0)
    views = obs["observation"]
    assert views.shape == (2, 128, 128, 3) and views.dtype == np.uint8
    for view in views:
        assert view.std() > 10
    assert np.abs(views[0].astype(int) - views[1]).mean() > 10
    assert not np.array_equal(obs["goal"], views)


def test_cube_colours_appear_where_the_cubes_are(pixel_env):
    palette = chroma([rgba[:3] for _, rgba in PALETTE])
    hits, checks = 0, 0
    for seed in range(4):
        obs, info = pixel_env.reset(seed=seed)
        # Lift the arm out of the way so no cube is hidden behind it.
        pixel_env.data.qpos[:6] = [-np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0]
        mujoco.mj_forward(pixel_env.model, pixel_env.data)
        views = pixel_env.render_views()
        for i, colour in enumerate(info["colors"]):
            expected = [name for name, _ in PALETTE].index(colour)
            top = pixel_env.cube_positions[i] + [0, 0, 0.015]
            for v, camera in enumerate(("front_pixels", "side_pixels")):
                row, col = project_to_pixel(pixel_env.model, pixel_env.data, camera, top, 128, 128)
                patch = views[v, int(row) - 1 : int(row) + 2, int(col) - 1 : int(col) + 2].reshape(-1, 3)
                nearest = np.argmin(np.linalg.norm(palette - chroma(np.median(patch, axis=0)), axis=1))
                hits += nearest == expected
                checks += 1
    assert hits / checks >= 0.9, f"{hits}/{checks} cube positions show their cube's colour"


def test_render_returns_front_view():
    env = CubeEnv(num_cubes=2, obs_type="state", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, env.render_views([0])[0])
    _, info = env.reset(seed=1)
    assert info["goal_frame"].shape == (128, 128, 3) and not np.array_equal(info["goal_frame"], env.render())


def test_render_quality_never_changes_physics():
    fast = CubeEnv(num_cubes=3, obs_type="pixels", render_quality="fast")
    full = CubeEnv(num_cubes=3, obs_type="pixels", render_quality="full")
    obs_fast, _ = fast.reset(seed=4)
    obs_full, _ = full.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, 5)
        obs_fast, *_ = fast.step(a)
        obs_full, *_ = full.step(a)
    np.testing.assert_array_equal(fast.data.qpos, full.data.qpos)
    # Same scene, drawn two ways: close on average (shadows and mesh detail differ).
    diff = np.abs(obs_fast["observation"].astype(int) - obs_full["observation"]).mean()
    assert 0 < diff < 25
