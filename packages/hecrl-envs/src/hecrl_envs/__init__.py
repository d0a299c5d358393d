"""HECRL environments. Importing this module registers the ``HECRL/`` Gymnasium IDs.

    import gymnasium as gym
    import hecrl_envs
    env = gym.make("HECRL/PPP-Cube-3-v0")            # or, with no import:
    env = gym.make("hecrl_envs:HECRL/PPP-Cube-3-v0")

Headless rendering: MuJoCo picks its OpenGL backend when it is first imported. With no display and
no ``MUJOCO_GL`` set, we default it to ``egl`` (set ``MUJOCO_GL`` yourself to choose another).
"""

import os
import sys
import warnings

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    if "mujoco" in sys.modules:
        warnings.warn(
            "mujoco was imported before hecrl_envs with MUJOCO_GL unset on a machine without a display: "
            "pixel observations will fail. Set MUJOCO_GL=egl in the environment, or import hecrl_envs first.",
            stacklevel=2,
        )
    else:
        os.environ["MUJOCO_GL"] = "egl"

from hecrl_envs.registration import ENV_IDS, register_envs  # noqa: E402

__version__ = "0.1.0"
__all__ = ["ENV_IDS", "register_envs"]

register_envs()
