"""Numbered evaluation episodes on Gymnasium's AsyncVectorEnv, driven from the policy process.

``EpisodeVector`` runs ``num_envs`` env workers (``hecrl_data.eval_envs.EvaluationEpisodes`` in each).
``start({worker: episode})`` resets those workers into those episodes (one ``reset`` with a
``reset_mask``; autoreset is off, so nothing restarts behind our back), ``step(actions)`` steps every
worker (an idle one returns at once) and returns the results of the episodes that ended.

Processes: ``fork`` where it is safe (fast: nothing is imported again, the env model is compiled once in
the parent and shared), ``forkserver`` once this process has rendered with OpenGL (a forked child of a
process with a live EGL context hangs on its first frame; the policy process itself never renders).
Workers ignore Ctrl-C (the main process closes them), die with their parent, and run single-threaded.
A worker error, a dead worker or a call that takes longer than ``timeout`` seconds ends the evaluation
with an ``EvaluationError`` naming the episode; leaving the ``with`` block by an exception (Ctrl-C
included) terminates every worker.
"""

from __future__ import annotations

import importlib
import inspect
import multiprocessing
import os
import time
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import load_env_creator
from gymnasium.vector import AsyncVectorEnv, AutoresetMode

from hecrl_data.eval_envs import EpisodeError, EpisodePlan, make_worker_env

START_METHODS = ("auto", "fork", "forkserver", "spawn")


class EvaluationError(RuntimeError):
    """An evaluation could not finish: a worker raised or died; the message names the episode."""


def cpu_count() -> int:
    """Cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def env_creator(env_id: str):
    """The class (or function) registered for ``env_id`` (``module:ID`` imports the module first)."""
    module, _, name = env_id.rpartition(":")
    if module:
        importlib.import_module(module)
    entry_point = gym.spec(name).entry_point
    return load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point


def accepts(creator, keyword: str) -> bool:
    """Whether the env constructor takes ``keyword``."""
    try:
        parameters = inspect.signature(creator).parameters
    except (TypeError, ValueError):
        return False
    return keyword in parameters or any(p.kind is p.VAR_KEYWORD for p in parameters.values())


GL_DRIVERS = ("_dri.so", "libgallium", "libnvidia-egl", "libnvidia-glcore")  # loaded by a first GL context


def rendering_started() -> bool:
    """Whether this process has created an OpenGL context (its driver is mapped). A forked child of such
    a process hangs on its first frame. Off Linux (no /proc/self/maps) assume it has."""
    maps = Path("/proc/self/maps")
    if not maps.exists():
        return True
    return any(driver in line for line in maps.read_text().splitlines() for driver in GL_DRIVERS)


def resolve_start_method(name: str) -> str:
    """``auto``: fork unless this process has rendered with OpenGL (then forkserver), where they exist."""
    if name not in START_METHODS:
        raise ValueError(f"eval.start_method={name!r} is not one of {START_METHODS}")
    available = multiprocessing.get_all_start_methods()
    if name == "auto":
        preferred = ("forkserver", "spawn") if rendering_started() else ("fork", "forkserver", "spawn")
        name = next(m for m in preferred if m in available)
    elif name not in available:
        raise ValueError(f"eval.start_method={name!r} is not available here; available: {available}")
    if name == "forkserver":
        # The server imports these once; every worker forks from it (and never imports torch).
        multiprocessing.get_context("forkserver").set_forkserver_preload(["__main__", "hecrl_data.eval_envs"])
    return name


class EpisodeVector:
    """Evaluation episodes by number on ``num_envs`` AsyncVectorEnv workers (see the module docstring).

    ``recorders``: workers 0..recorders-1 render (``render_mode="rgb_array"``, at ``video_size`` px where
    the env takes ``render_size``); the plan's video episodes must be started on them."""

    def __init__(
        self,
        env_id: str,
        env_kwargs: dict,
        plan: EpisodePlan,
        num_envs: int,
        recorders: int = 0,
        video_size: int | None = None,
        start_method: str = "auto",
        timeout: float | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs} must be >= 1")
        render = dict(render_mode="rgb_array")
        if video_size is not None and accepts(env_creator(env_id), "render_size"):
            render["render_size"] = video_size
        fns = [
            partial(make_worker_env, i, env_id, {**env_kwargs, **(render if i < recorders else {})}, plan)
            for i in range(num_envs)
        ]
        self.plan, self.num_envs, self.recorders, self.timeout = plan, num_envs, recorders, timeout
        self.episodes = np.full(num_envs, -1, dtype=np.int64)  # the episode each worker runs; -1: idle
        self.envs = AsyncVectorEnv(
            fns, context=resolve_start_method(start_method), autoreset_mode=AutoresetMode.DISABLED
        )
        self.single_action_space = self.envs.single_action_space

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback):
        self.close(terminate=kind is not None)

    def close(self, terminate: bool = False) -> None:
        if not self.envs.closed:
            self.envs.close(terminate=terminate)

    @property
    def live(self) -> np.ndarray:
        """Workers running an episode."""
        return self.episodes >= 0

    def start(self, assignment: dict[int, int | None]) -> tuple[dict, dict]:
        """Reset worker w into episode ``assignment[w]`` (None: idle); returns the batched observations of
        all workers (the others unchanged) and the reset infos."""
        for worker, episode in assignment.items():
            if episode is not None and episode < self.plan.videos and worker >= self.recorders:
                raise ValueError(f"episode {episode} is recorded, so it must run on a rendering worker")
        episodes = [assignment.get(w) for w in range(self.num_envs)]
        mask = np.array([w in assignment for w in range(self.num_envs)])
        for worker, episode in assignment.items():
            self.episodes[worker] = -1 if episode is None else episode
        envs = self.envs
        envs.reset_async(options={"episodes": episodes, "reset_mask": mask})
        return self._guard(lambda: envs.reset_wait(timeout=self.timeout))

    def step(self, actions: np.ndarray) -> tuple[dict, dict[int, dict]]:
        """Step every worker; returns the observations and {worker: episode_result} of the episodes that
        ended (those workers are idle until started again)."""
        envs = self.envs
        envs.step_async(actions)
        obs, _, terminated, truncated, infos = self._guard(lambda: envs.step_wait(timeout=self.timeout))
        finished = {}
        results = infos.get("episode_result", {})
        for worker in np.flatnonzero(self.live & (terminated | truncated)):
            finished[int(worker)] = {
                key: float(values[worker])
                for key, values in results.items()
                if not key.startswith("_") and results[f"_{key}"][worker]
            }
            self.episodes[worker] = -1
        return obs, finished

    def set_overlay(self, overlays: list) -> None:
        """What each worker draws into its next recorded frame (see ``EvaluationEpisodes``)."""
        self._guard(lambda: self.envs.set_attr("overlay", overlays))

    def _guard(self, call):
        """Run a vector-env call; turn a worker's failure (or a call past ``timeout``) into one error."""
        try:
            return call()
        except EpisodeError as error:
            raise EvaluationError(f"evaluation stopped: {error}") from error
        except (EOFError, ConnectionError, multiprocessing.TimeoutError) as error:
            raise EvaluationError(f"evaluation stopped: {self._lost_workers()}") from error
        except Exception as error:
            raise EvaluationError(
                f"evaluation stopped: an env worker failed: {type(error).__name__}: {error}"
            ) from error

    def _lost_workers(self) -> str:
        """Which workers died or are silent, and the episodes they ran."""
        processes = self.envs.processes
        deadline = time.monotonic() + 2.0  # a worker whose pipe just closed may not be reaped yet
        while True:
            dead = [i for i, p in enumerate(processes) if p.exitcode is not None]
            if dead or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        if dead:
            lost = ", ".join(
                f"episode {self.episodes[i]} (worker {i}, exit code {processes[i].exitcode})" for i in dead
            )
            return f"the env worker running {lost} died"
        pipes = self.envs.parent_pipes
        silent = [i for i, p in enumerate(pipes) if p is not None and not p.poll()]
        lost = ", ".join(f"episode {self.episodes[i]} (worker {i})" for i in silent)
        return f"the env worker running {lost} did not answer within {self.timeout} s"
