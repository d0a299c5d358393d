"""Shared test setup: headless MuJoCo rendering before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

# Importing triton (which torch's optimisers pull in lazily, through torch._dynamo) after Mesa's EGL
# driver is loaded crashes the process; hecrl_agents imports triton up front, so import it first here.
import hecrl_agents  # noqa: E402, F401
from hecrl_agents.malloc import tune_malloc  # noqa: E402

tune_malloc()  # as hecrl-train does: reuse freed activation memory (faster CPU tests)
