"""Shared test setup: headless MuJoCo rendering before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")


def _share_the_cores_between_xdist_workers() -> None:
    """Under pytest-xdist (the default run: ``-n auto``) each worker gets its share of the cores, set in
    the environment before torch starts, so that the workers and the hecrl-* processes their tests start
    never oversubscribe the machine (two default-threaded torch processes on 2 cores each ran ~15x
    slower than one alone)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers < 1:
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    threads = str(max(1, cores // workers))
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[name] = threads


_share_the_cores_between_xdist_workers()

# Importing triton (which torch's optimisers pull in lazily, through torch._dynamo) after Mesa's EGL
# driver is loaded crashes the process; hecrl_agents imports triton up front, so import it first here.
import hecrl_agents  # noqa: E402, F401
from hecrl_agents.malloc import tune_malloc  # noqa: E402

tune_malloc()  # as hecrl-train does: reuse freed activation memory (faster CPU tests)

if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    import torch  # noqa: E402

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))  # in case torch started before this file
