"""The ecosystem's goal-env base class, ``gymnasium_robotics.core.GoalEnv``, for every HECRL env.

Importing gymnasium_robotics prints, at every import, a notice about the reward functions of its own
Adroit hand envs (kept in ``farama_notifications``). It concerns none of our envs, so it is dropped
before the import instead of reaching every hecrl command's output.
"""

from __future__ import annotations

import farama_notifications

farama_notifications.notifications.pop("gymnasium_robotics", None)

from gymnasium_robotics.core import GoalEnv  # noqa: E402  (after the notice is dropped)

__all__ = ["GoalEnv"]
