"""Shared test setup: headless MuJoCo rendering before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")


def _share_the_cores_between_xdist_workers() -> None:
    """Under pytest-xdist (the default run: ``-n auto``) each worker gets its own slice of the cores,
    pinned, with that many torch threads, set before torch starts. The env workers, sweep jobs and
    hecrl-* processes its tests start inherit the slice, so one worker's tests never oversubscribe the
    other's core (two default-threaded torch processes on 2 cores each ran ~15x slower than one alone),
    and every default that counts cores (eval.num_envs, sweep jobs) counts the slice."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers < 1:
        return
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    threads = str(max(1, (len(cores) or os.cpu_count() or 1) // workers))
    if cores and workers <= len(cores):  # more workers than cores: shared, unpinned
        index = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0) % workers
        mine = cores[index::workers]  # disjoint slices, every core used
        os.sched_setaffinity(0, mine)
        threads = str(len(mine))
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
