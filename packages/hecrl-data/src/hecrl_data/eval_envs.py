"""The env side of parallel evaluation: numbered episodes in vector-env worker processes.

Evaluation episode k is a pure function of k: it resets with seed ``seed + k`` (and, for envs that declare
``evaluation_tasks``, ``options={"task_id": tasks[k % len(tasks)]}``), so results do not depend on how many
workers run the episodes or in which order. ``EvaluationEpisodes`` wraps one worker's env:

- ``reset(options={"episodes": [...]})`` starts the episode the list names for this worker (the list has
  one entry per worker, ``None`` leaving the worker idle: an idle worker answers ``step`` with its last
  observation without stepping its env). With ``redraw_solved``, a task whose goal already holds at reset
  is redrawn with seeds derived from (seed + k, attempt); the reset info says whether the first draw was
  solved (``solved_at_reset``) and how often it was redrawn.
- ``step`` returns an empty info until the episode's last step, whose info holds only
  ``episode_result``: the paper's final-step metrics (success, success fraction, coverage or subtask
  progress where the env reports them), the return, the interaction rate and the step count (the
  per-step infos stay in the worker: less to pickle every step).
- Episodes ``k < videos`` are recorded as ``episode_<k>.mp4`` by the worker itself: the front view (with
  the subgoal the main process sets in ``overlay`` as ghosts, or a picture of it beside the view) and the
  goal frame. Only workers made with ``render_mode="rgb_array"`` can record.
- An exception inside the env is re-raised as ``EpisodeError`` naming the episode, its seed and step.

This module imports no torch: env workers stay light.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from hecrl_data.envs import make_env

MAX_REDRAWS = 100
WORKER_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS")
GAP = 4  # white pixels between the panels of a video frame


class EpisodeError(RuntimeError):
    """An evaluation episode failed inside its env; the message names the episode, seed and step."""


@dataclass(frozen=True)
class EpisodePlan:
    """How every evaluation episode is set up, the same in every worker."""

    seed: int
    """Episode k resets with seed + k."""
    tasks: tuple[int, ...] = ()
    """Episode k resets with options={"task_id": tasks[k % len(tasks)]} (empty: no options)."""
    redraw_solved: bool = False
    """Redraw a task whose goal already holds at reset (deterministically)."""
    video_dir: str | None = None
    """Where episode_<k>.mp4 go; None: no videos."""
    videos: int = 0
    """Episodes k < videos are recorded."""

    def reset_kwargs(self, episode: int, attempt: int = 0) -> dict:
        """The seed and options of episode ``episode`` (``attempt`` > 0: a redraw)."""
        seed = self.seed + episode
        if attempt:
            seed = int(np.random.SeedSequence([seed, attempt]).generate_state(1)[0])
        options = {"task_id": self.tasks[episode % len(self.tasks)]} if self.tasks else None
        return {"seed": seed, "options": options}


class EvaluationEpisodes(gym.Wrapper):
    """One vector-env worker's env, running numbered evaluation episodes (see the module docstring)."""

    def __init__(self, env: gym.Env, worker: int, plan: EpisodePlan):
        super().__init__(env)
        self.worker, self.plan = worker, plan
        self.episode: int | None = None
        self.overlay: dict | None = None  # set by the main process before a recorded step
        self._last_obs = None
        self._seed = 0
        self._totals = (0.0, 0, 0)  # return, steps with an agent-object interaction, steps
        self._video = None
        self._goal_frame = None
        self._panel = None

    # ----- episodes -----
    def reset(self, *, seed=None, options=None):
        if seed is not None or not options or "episodes" not in options:
            raise ValueError(
                "EvaluationEpisodes.reset takes options={'episodes': [episode per worker]} and no seed: "
                "episode k's seed and task follow from k"
            )
        self._close_video()
        episode = options["episodes"][self.worker]
        self.episode = None if episode is None else int(episode)
        if self.episode is None:  # idle until the next reset
            if self._last_obs is None:
                raise ValueError(f"worker {self.worker} was told to idle before it ran any episode")
            return self._last_obs, {}
        obs, info = self._reset_episode()
        self._last_obs, self._totals = obs, (0.0, 0, 0)
        goal_frame = info.pop("goal_frame", None)  # kept here: videos are written by this worker
        if self.plan.video_dir is not None and self.episode < self.plan.videos:
            self._start_video(goal_frame)
        return obs, info

    def _reset_episode(self):
        k = self.episode
        kwargs = self.plan.reset_kwargs(k)
        obs, info = self._reset_with(kwargs, "reset")
        solved = bool(info.get("is_success", False))
        attempt = 0
        while self.plan.redraw_solved and info.get("is_success", False):
            attempt += 1
            if attempt > MAX_REDRAWS:
                raise EpisodeError(
                    f"episode {k}: the goal still holds at reset after {MAX_REDRAWS} redraws; this env's "
                    "tasks cannot be redrawn unsolved (evaluate with eval.redraw_solved=false)"
                )
            kwargs = self.plan.reset_kwargs(k, attempt)
            obs, info = self._reset_with(kwargs, "redraw")
        self._seed = kwargs["seed"]
        info.update(episode=k, episode_seed=self._seed, solved_at_reset=solved, redraws=attempt)
        return obs, info

    def _reset_with(self, kwargs: dict, what: str):
        return self._guarded(f"{what} (seed {kwargs['seed']})", lambda: self.env.reset(**kwargs))

    def step(self, action):
        if self.episode is None:
            return self._last_obs, 0.0, False, False, {}
        if self._video is not None:
            self._guarded("video frame", lambda: self._record(self.overlay))
        steps = self._totals[2]
        obs, reward, terminated, truncated, info = self._guarded(
            f"step {steps} (seed {self._seed})", lambda: self.env.step(action)
        )
        total, moved, steps = self._totals
        moved += bool(info.get("was_agent_object_interaction", False))
        self._totals = (total + float(reward), moved, steps + 1)
        self._last_obs = obs
        if not (terminated or truncated):
            return obs, reward, terminated, truncated, {}  # nothing to send back before the end
        result = self._result(info)
        if self._video is not None:  # the final state; a picture of the subgoal stays to keep the width
            final = {"panel": self._panel} if self._panel is not None else None
            self._guarded("video frame", lambda: self._record(final))
            self._close_video()
        self.episode = None
        return obs, reward, terminated, truncated, {"episode_result": result}

    def _result(self, info: dict) -> dict:
        """The paper's final-step metrics of the finished episode (all floats)."""
        total, moved, steps = self._totals
        result = {
            "success": float(info.get("is_success", 0.0)),
            "success_fraction": float(info.get("success_fraction", 0.0)),
            "return": total,
            "interaction_rate": moved / steps,
            "steps": float(steps),
        }
        for key in ("final_coverage", "subtask_progress", "task_id"):
            if key in info:
                result[key] = float(info[key])
        return result

    def _guarded(self, what: str, call):
        try:
            return call()
        except EpisodeError:
            raise
        except Exception as error:
            raise EpisodeError(
                f"episode {self.episode}: {what} failed: {type(error).__name__}: {error}"
            ) from error

    # ----- videos -----
    def _start_video(self, goal_frame) -> None:
        import imageio.v2 as imageio

        if self.env.render_mode != "rgb_array":
            raise EpisodeError(
                f"episode {self.episode} is to be recorded, but worker {self.worker} cannot render"
            )
        path = Path(self.plan.video_dir) / f"episode_{self.episode:03d}.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        fps = self.env.metadata.get("render_fps", 20)
        self._video = imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1)
        self._goal_frame, self._panel = goal_frame, None

    def _record(self, overlay: dict | None) -> None:
        base = self.env.unwrapped
        ghost = (overlay or {}).get("ghost")
        if ghost is not None and hasattr(base, "render_subgoal"):
            size = {"size": base.render_size} if hasattr(base, "render_size") else {}
            camera = base.render_subgoal(np.asarray(ghost), views=[0], **size)[0]
        else:
            camera = self.env.render()
        panels = [camera]
        if overlay is not None and overlay.get("panel") is not None:
            self._panel = overlay["panel"]
            panels.append(self._panel)
        if self._goal_frame is not None:
            panels.append(self._goal_frame)
        self._video.append_data(side_by_side(panels))

    def _close_video(self) -> None:
        if self._video is not None:
            self._video.close()
            self._video = None

    def close(self):
        self._close_video()
        super().close()


def side_by_side(images: Sequence[np.ndarray]) -> np.ndarray:
    """uint8 (H, W, 3) images in a row with white gaps, each scaled (nearest) to the first one's height."""
    height = images[0].shape[0]
    row = []
    for image in images:
        if image.shape[0] != height:
            width = round(image.shape[1] * height / image.shape[0])
            image = resize_nearest(image, (height, width))
        if row:
            row.append(np.full((height, GAP, 3), 255, dtype=np.uint8))
        row.append(image)
    return np.concatenate(row, axis=1)


def resize_nearest(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    rows = (np.arange(shape[0]) * image.shape[0] / shape[0]).astype(int)
    cols = (np.arange(shape[1]) * image.shape[1] / shape[1]).astype(int)
    return image[rows][:, cols]


# ----- worker processes -----
def make_worker_env(worker: int, env_id: str, env_kwargs: dict, plan: EpisodePlan) -> EvaluationEpisodes:
    """The env of vector worker ``worker`` (the ``env_fns`` entry of an AsyncVectorEnv). In a worker
    process it first makes the process a well-behaved child (``prepare_worker_process``)."""
    if multiprocessing.parent_process() is not None:
        prepare_worker_process()
    return EvaluationEpisodes(make_env(env_id, **env_kwargs), worker, plan)


def prepare_worker_process() -> None:
    """One thread per library (the cores belong to the policy process and the other workers); Ctrl-C is
    left to the main process, which shuts the workers down; SIGTERM ends a worker quietly (a forked one
    would otherwise run its parent's handler: a trainer's, which raises, printing a traceback when a
    scheduler or ``kill`` signals every process of a job); the worker dies with its parent (Linux)."""
    for name in WORKER_THREAD_VARIABLES:
        os.environ[name] = "1"  # read when those libraries start their pools (Mesa's llvmpipe: first frame)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM))
    parent = multiprocessing.parent_process()
    if parent is not None and not parent.is_alive():  # it died before the line above
        os._exit(1)
