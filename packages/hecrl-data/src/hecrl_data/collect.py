"""Collection: run an environment's scripted policy into a dataset directory.

Every episode is determined by (seed, split, index) alone: its env seed and policy seed come from
``numpy.random.SeedSequence([seed, split, index])``. Workers (one env each) write the episode files
themselves, atomically, so the dataset is the same array for array whatever the worker count, a killed
run keeps every finished episode, and ``--resume`` collects only the missing ones.

The scripted policy comes from the environment (``env.unwrapped.scripted_policy(rng, **settings)``,
then ``policy.reset()`` after each reset and ``policy(obs)`` for each action), so this module needs no
environment package of its own.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import multiprocessing
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hecrl_data.dataset import SPLITS, Dataset, episode_path, write_metadata
from hecrl_data.envs import make_env, qualified_env_id
from hecrl_data.episode_file import FORMAT_VERSION, DatasetError, write_episode

SPLIT_IDS = {"train": 0, "val": 1}
MAX_ATTEMPTS = 10  # tries per episode when the policy's health check rejects it


@dataclass
class CollectConfig:
    """Collect a dataset with an environment's scripted data-collection policy."""

    env: str
    """Gymnasium ID, bare (HECRL/PPP-Cube-3-v0) or module-qualified (hecrl_envs:HECRL/PPP-Cube-3-v0)."""
    episodes: int
    """Number of training episodes."""
    out: Path
    """Dataset directory to create (or to continue with --resume)."""
    obs_type: str = "state"
    """Observation modality passed to the env: 'state' or 'pixels'."""
    workers: int = 1
    """Worker processes, one env each. The data do not depend on it."""
    seed: int = 0
    """Seeds every episode (env and policy) through SeedSequence([seed, split, index])."""
    val_fraction: float = 0.1
    """Validation episodes = round(val_fraction * episodes)."""
    episode_length: int | None = None
    """Steps per episode; default: the policy's own (reference: 400 for PPP-Cube, 1000 for Stack-Cube)."""
    resume: bool = False
    """Continue an interrupted or smaller dataset in --out up to the requested size."""
    env_kwargs: dict[str, str | int | float | bool] = field(default_factory=dict)
    """Extra constructor arguments for the env, e.g. --env-kwargs identity random_slot."""
    policy_kwargs: dict[str, str | int | float | bool] = field(default_factory=dict)
    """Settings for the scripted policy, e.g. --policy-kwargs p_random_action 0.05."""


def episode_seeds(seed: int, split: str, index: int, attempt: int = 0) -> tuple[int, int]:
    """(env seed, policy seed) of an episode; a retried episode (``attempt`` > 0) gets fresh ones."""
    entropy = [seed, SPLIT_IDS[split], index] + ([attempt] if attempt else [])
    env_seed, policy_seed = np.random.SeedSequence(entropy).generate_state(2)
    return int(env_seed), int(policy_seed)


def _flatten(prefix: str, value) -> dict[str, np.ndarray]:
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            out.update(_flatten(f"{prefix}/{key}", item))
        return out
    return {prefix: np.asarray(value)}


def _numeric_infos(info: dict) -> dict[str, np.ndarray]:
    """The per-step info values a dataset keeps: numbers, booleans and numeric arrays."""
    out = {}
    for key, value in info.items():
        array = np.asarray(value)
        if array.dtype.kind in "biuf":
            out[f"infos/{key}"] = array
    return out


def run_episode(env, policy, env_seed: int, steps: int) -> dict[str, np.ndarray]:
    """One episode of ``steps`` transitions (fewer if it terminates) in the Minari layout."""
    obs, _ = env.reset(seed=env_seed)
    policy.reset()
    series: dict[str, list] = {key: [value] for key, value in _flatten("observations", obs).items()}
    actions, rewards, terminations, truncations, infos = [], [], [], [], {}
    for _ in range(steps):
        action = policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        for key, value in _flatten("observations", obs).items():
            series[key].append(value)
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        truncations.append(truncated)
        for key, value in _numeric_infos(info).items():
            infos.setdefault(key, []).append(value)
        if terminated:
            break
    truncations[-1] = truncations[-1] or not terminations[-1]  # the episode ends here either way
    arrays = {key: np.stack(values) for key, values in series.items()}
    arrays["actions"] = np.asarray(actions, dtype=np.float32)
    arrays["rewards"] = np.asarray(rewards, dtype=np.float32)
    arrays["terminations"] = np.asarray(terminations, dtype=bool)
    arrays["truncations"] = np.asarray(truncations, dtype=bool)
    arrays.update({key: np.stack(values) for key, values in infos.items() if len(values) == len(actions)})
    return arrays


# ----- worker processes -----
_WORKER: dict = {}


def _init_worker(
    env_id: str, env_kwargs: dict, steps: int, policy_kwargs: dict, root: str, seed: int
) -> None:
    env = make_env(env_id, max_episode_steps=steps, **env_kwargs)
    _WORKER.update(env=env, steps=steps, policy_kwargs=policy_kwargs, root=Path(root), seed=seed)


def _collect_one(task: tuple[str, int]) -> tuple[str, int, int, dict, int]:
    """Collect and write one episode. A policy with an ``episode_ok(arrays)`` health check gets up to
    MAX_ATTEMPTS tries, each from seeds of its own (so the data stay deterministic)."""
    split, index = task
    w = _WORKER
    for attempt in range(MAX_ATTEMPTS):
        env_seed, policy_seed = episode_seeds(w["seed"], split, index, attempt)
        policy = w["env"].unwrapped.scripted_policy(np.random.default_rng(policy_seed), **w["policy_kwargs"])
        arrays = run_episode(w["env"], policy, env_seed, w["steps"])
        if getattr(policy, "episode_ok", None) is None or policy.episode_ok(arrays):
            break
    else:
        raise DatasetError(
            f"{split} episode {index} failed the policy's health check {MAX_ATTEMPTS} times in a row; "
            "the env or the policy is broken"
        )
    nbytes = write_episode(episode_path(w["root"], split, index), arrays)
    keys = {k: {"shape": list(v.shape[1:]), "dtype": v.dtype.str} for k, v in arrays.items()}
    return split, len(arrays["actions"]), nbytes, keys, attempt


# ----- the command -----
def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("hecrl-data", "hecrl-envs", "gymnasium", "numpy", "mujoco", "zstandard"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def _policy_description(env, steps_override: int | None, policy_kwargs: dict) -> tuple[dict, int]:
    policy = env.unwrapped.scripted_policy(np.random.default_rng(0), **policy_kwargs)
    settings = getattr(policy, "settings", None)
    settings = dataclasses.asdict(settings) if dataclasses.is_dataclass(settings) else dict(policy_kwargs)
    steps = steps_override or getattr(policy, "episode_length", None)
    if steps is None:
        raise ValueError("the policy has no default episode_length; pass --episode-length")
    return {"name": type(policy).__name__, "settings": settings}, int(steps)


def _check_resumable(existing: dict, metadata: dict) -> None:
    for key in ("env_id", "env_kwargs", "seed", "episode_length", "collector"):
        if existing.get(key) != metadata.get(key):
            raise DatasetError(
                f"--resume: the dataset was collected with {key}={existing.get(key)!r}, this run asks for "
                f"{metadata.get(key)!r}; use the original settings or a new --out"
            )


def collect(config: CollectConfig) -> Dataset:
    """Collect (or complete, with ``resume``) the dataset described by ``config``."""
    if config.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {config.episodes}")
    if config.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {config.workers}")
    if not 0.0 <= config.val_fraction < 1.0:
        raise ValueError(f"--val-fraction must be in [0, 1), got {config.val_fraction}")
    env_id = qualified_env_id(config.env)
    env_kwargs = {"obs_type": config.obs_type, **config.env_kwargs}
    probe = make_env(env_id, **env_kwargs)
    # An env may name the constructor arguments its data are collected with (Scene: random scenes
    # instead of the evaluation tasks); the user's --env-kwargs win.
    defaults = getattr(probe.unwrapped, "collection_env_kwargs", None) or {}
    if any(key not in env_kwargs for key in defaults):
        env_kwargs = {**defaults, **env_kwargs}
        probe.close()
        probe = make_env(env_id, **env_kwargs)
    collector, steps = _policy_description(probe, config.episode_length, config.policy_kwargs)
    probe.close()
    if steps < 1:
        raise ValueError(f"--episode-length must be >= 1, got {steps}")
    requested = {"train": config.episodes, "val": int(round(config.val_fraction * config.episodes))}

    root = Path(config.out)
    metadata = {  # (JSON round trip below: tuples become lists, as they will be on disk)
        "format": FORMAT_VERSION,
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "episode_length": steps,
        "collector": collector,
        "seed": config.seed,
        "episodes": requested,
    }
    metadata = json.loads(json.dumps(metadata))
    if (root / "metadata.json").exists():
        if not config.resume:
            raise DatasetError(
                f"{root} already holds a dataset; pass --resume to complete it or choose a new --out"
            )
        existing = json.loads((root / "metadata.json").read_text())
        _check_resumable(existing, metadata)
        metadata = {**existing, "episodes": requested}
    else:
        (root / "episodes").mkdir(parents=True, exist_ok=True)
        metadata.update(created=datetime.datetime.now().astimezone().isoformat(timespec="seconds"))
        metadata.update(versions=_versions(), keys={}, transitions={})
    for stale in (root / "episodes").glob(".*.tmp"):  # an episode in flight when a run was killed
        stale.unlink()
    write_metadata(root, metadata)

    present = Dataset(root)
    if not metadata.get("keys"):  # a run killed between its first episode file and the metadata update
        for split in SPLITS:
            if present.episodes(split):
                with present.open_episode(present.episodes(split)[0], split) as ep:
                    metadata["keys"] = {
                        k: {"shape": v["shape"][1:], "dtype": v["dtype"]} for k, v in ep.index.items()
                    }
                write_metadata(root, metadata)
                break
    todo = [(s, i) for s in SPLITS for i in range(requested[s]) if i not in set(present.episodes(s))]
    transitions = {s: sum(present.episode_length(i, s) for i in present.episodes(s)) for s in SPLITS}
    bar = tqdm(total=steps * len(todo), unit="transition", unit_scale=True, desc=f"collecting {config.env}")
    args = (env_id, env_kwargs, steps, config.policy_kwargs, str(root), config.seed)
    started = time.perf_counter()
    if config.workers == 1:
        _init_worker(*args)
        results = map(_collect_one, todo)
        _run(results, metadata, transitions, root, bar)
    else:
        with multiprocessing.get_context("spawn").Pool(config.workers, _init_worker, args) as pool:
            _run(pool.imap_unordered(_collect_one, todo), metadata, transitions, root, bar)
    bar.close()
    metadata["transitions"] = transitions
    metadata["collection_seconds"] = round(
        metadata.get("collection_seconds", 0) + time.perf_counter() - started, 1
    )
    write_metadata(root, metadata)
    return Dataset(root)


def _run(results, metadata: dict, transitions: dict, root: Path, bar: tqdm) -> None:
    for split, length, _nbytes, keys, retries in results:
        metadata["rejected_episodes"] = metadata.get("rejected_episodes", 0) + retries
        if not metadata["keys"]:
            metadata["keys"] = keys
            write_metadata(root, metadata)
        elif keys != metadata["keys"]:
            raise DatasetError(f"episode keys changed during collection: {keys} vs {metadata['keys']}")
        transitions[split] += length
        bar.update(length)
