"""The HECRL IDs register on import, and the module-qualified form works in a fresh interpreter."""

import os
import subprocess
import sys

import gymnasium as gym
import pytest

import hecrl_envs

EXPECTED_LIMITS = {
    **{
        f"HECRL/PPP-Cube-{n}-v0": steps
        for n, steps in zip(range(1, 7), (500, 800, 1000, 1200, 1500, 2000), strict=True)
    },
    "HECRL/Stack-Cube-2-v0": 500,
    "HECRL/Stack-Cube-3-v0": 1000,
    "HECRL/Stack-Cube-4-2-v0": 1200,
}


def test_every_id_is_registered_with_the_paper_episode_limit():
    assert set(EXPECTED_LIMITS) <= set(hecrl_envs.ENV_IDS)
    for env_id, steps in EXPECTED_LIMITS.items():
        assert gym.spec(env_id).max_episode_steps == steps, env_id


def test_register_envs_is_idempotent():
    hecrl_envs.register_envs()
    gym.register_envs(hecrl_envs)
    assert gym.spec("HECRL/PPP-Cube-3-v0").kwargs["num_cubes"] == 3


@pytest.mark.parametrize(
    ("env_id", "layout", "cubes"),
    [("HECRL/Stack-Cube-2-v0", "stack", 2), ("HECRL/Stack-Cube-4-2-v0", "stack_pairs", 4)],
)
def test_stack_variants(env_id, layout, cubes):
    env = gym.make(env_id)
    assert env.unwrapped.goal_layout == layout
    assert env.unwrapped.num_cubes == cubes


def test_module_qualified_id_in_a_fresh_interpreter():
    code = (
        "import gymnasium as gym, sys\n"
        "assert 'hecrl_envs' not in sys.modules\n"
        "env = gym.make('hecrl_envs:HECRL/PPP-Cube-3-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "print(obs['observation'].shape, env.spec.max_episode_steps)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "(4, 13) 1000"


def test_headless_import_order_is_explained():
    code = (
        "import os, warnings\n"
        "os.environ.pop('MUJOCO_GL', None); os.environ.pop('DISPLAY', None)\n"
        "import mujoco\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    import hecrl_envs\n"
        "print(any('MUJOCO_GL=egl' in str(w.message) for w in caught))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "True"
