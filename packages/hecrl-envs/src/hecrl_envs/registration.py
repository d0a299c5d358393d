"""The ``HECRL/`` Gymnasium IDs and their episode limits (the paper's evaluation lengths)."""

from __future__ import annotations

import gymnasium as gym

CUBE_ENTRY_POINT = "hecrl_envs.cube.env:CubeEnv"
PPP_MAX_STEPS = {1: 500, 2: 800, 3: 1000, 4: 1200, 5: 1500, 6: 2000}
# Stack variants: (id suffix, cubes, goal layout, episode limit).
STACK_VARIANTS = (("2", 2, "stack", 500), ("3", 3, "stack", 1000), ("4-2", 4, "stack_pairs", 1200))
TETRIS_ENTRY_POINT = "hecrl_envs.tetris.env:PushTetrisEnv"
TETRIS_MAX_STEPS = {1: 500, 2: 800, 3: 1000, 4: 1200, 5: 1500, 6: 2000, 7: 2000}
SCENE_ENTRY_POINT = "hecrl_envs.scene.env:SceneEnv"
SCENE_MAX_STEPS = 1000


def _specs() -> dict[str, dict]:
    specs = {}
    for n, steps in PPP_MAX_STEPS.items():
        specs[f"HECRL/PPP-Cube-{n}-v0"] = dict(
            entry_point=CUBE_ENTRY_POINT,
            max_episode_steps=steps,
            kwargs={"num_cubes": n, "goal_layout": "pick_place"},
        )
    for suffix, n, goal_layout, steps in STACK_VARIANTS:
        specs[f"HECRL/Stack-Cube-{suffix}-v0"] = dict(
            entry_point=CUBE_ENTRY_POINT,
            max_episode_steps=steps,
            kwargs={"num_cubes": n, "goal_layout": goal_layout},
        )
    for n, steps in TETRIS_MAX_STEPS.items():
        specs[f"HECRL/Push-Tetris-{n}-v0"] = dict(
            entry_point=TETRIS_ENTRY_POINT, max_episode_steps=steps, kwargs={"num_objects": n}
        )
    specs["HECRL/Scene-v0"] = dict(
        entry_point=SCENE_ENTRY_POINT, max_episode_steps=SCENE_MAX_STEPS, kwargs={}
    )
    return specs


ENV_IDS: tuple[str, ...] = tuple(_specs())


def register_envs() -> None:
    """Register every HECRL ID (idempotent: IDs already registered are left alone)."""
    for env_id, spec in _specs().items():
        if env_id not in gym.registry:
            gym.register(id=env_id, disable_env_checker=False, **spec)
