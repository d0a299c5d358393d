"""Experiment configs: dataclasses with one docstring per field, presets, files and dotted-key overrides.

A run is described by ``TrainConfig``. It is built from (in order): the defaults, the named ``preset``
(the paper's hyperparameters for one (environment, agent) pair), a config file (TOML or JSON), then
overrides. Files, presets and this module's functions name fields by dotted keys for nested groups
(``iql.alpha``; ``build_config(overrides=["iql.alpha=0.2"])``, ``set_key(config, "iql.alpha", 0.2)``);
on the command line the same fields are flags (``hecrl-train --iql.alpha 0.2``, ``hecrl_agents.cli``).
Unknown keys are an error that suggests the nearest valid key.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from hecrl_agents.ec_agents import SGIQLConfig
from hecrl_agents.ec_diffuser import ECDiffuserConfig
from hecrl_agents.eit import EITConfig
from hecrl_agents.iql import IQLConfig

AgentName = Literal["gciql", "hiql", "ec-iql", "ec-sgiql", "ec-diffuser"]
AGENTS = typing.get_args(AgentName)
ENTITY_AGENTS = ("ec-iql", "ec-sgiql", "ec-diffuser")


@dataclass
class EvalConfig:
    """How checkpoints are evaluated (the paper: final-step success, no early termination)."""

    episodes: int = 10
    """Evaluation episodes (the paper: 100 for PPP-Cube, 200 for Stack-Cube)."""
    max_steps: int | None = None
    """Steps per episode; None = the env's registered limit (1000 for PPP-Cube-3)."""
    seed: int = 10_000
    """Episode k resets with seed + k, so every checkpoint sees the same tasks."""
    videos: int = 2
    """Episodes recorded as mp4 (the first ones), goal shown beside the observation."""
    env_id: str | None = None
    """Evaluate on another ID (e.g. a generalisation variant); None = the dataset's."""
    num_envs: int | None = None
    """Env worker processes running episodes in parallel; None = the CPU cores (at most episodes)."""
    video_size: int = 384
    """Height of the video's camera frames (the agent's observations keep the env's image_size)."""
    redraw_solved: bool = False
    """Redraw (deterministically) tasks whose goal already holds at reset; off: the paper's protocol."""
    policy_threads: int | None = None
    """Torch threads of the policy process while evaluating; None = leave the process's setting (a sweep
    job's thread budget, else torch's default), measured faster than 1 for every case of bench_eval.py."""
    start_method: Literal["auto", "fork", "forkserver", "spawn"] = "auto"
    """How env workers start: auto (fork where safe, else forkserver), fork, forkserver or spawn."""
    worker_timeout: float | None = 600.0
    """Seconds one reset or step of the env workers may take before evaluation stops; None = no limit."""


@dataclass
class DataConfig:
    """Where the sampler keeps the dataset's arrays; the batches are the same either way."""

    storage: Literal["auto", "ram", "memmap"] = "auto"
    """ram (decompressed into memory), memmap (a flat cache file, built once per dataset and memory-mapped:
    bounded memory) or auto (memmap when the sampled keys exceed 1 GiB)."""
    cache_dir: str | None = None
    """Directory for the memmap cache when the dataset directory is read-only; None = DATASET/memmap-cache."""
    resident_limit_gb: float | None = None
    """memmap: cap on the cache pages the process keeps mapped (they count in its RSS), in GB; None = no cap
    (the kernel reclaims them under pressure). Sampling slows down on caches much larger than the cap."""


@dataclass
class TrainConfig:
    """One offline training run of a goal-conditioned agent on a hecrl-data dataset."""

    dataset: str = ""
    """Dataset directory (made by hecrl-collect)."""
    agent: AgentName = "gciql"
    """Which agent: gciql, hiql (flat MLPs), ec-iql, ec-sgiql (EIT; the paper's method) or ec-diffuser."""
    preset: str | None = None
    """Hyperparameter preset (hecrl-train --help lists them), applied before the config file and the flags."""
    out: str = "runs/train"
    """Run directory: config.json, checkpoints/, tensorboard/, eval/."""
    steps: int = 100_000
    """Gradient updates (the paper: 2.5M for PPP-Cube)."""
    batch_size: int = 512
    """Batch size."""
    seed: int = 0
    """Seeds the networks and the batch sampler."""
    device: str = "cpu"
    """cpu or cuda."""
    compile: Literal["auto", "on", "off"] = "auto"
    """torch.compile the losses: on, off (plain eager), or auto (on for runs of at least
    hecrl_agents.compiled.AUTO_MIN_UPDATES updates, where compiling pays for itself; off for shorter)."""
    log_every: int = 1000
    """TensorBoard scalars every this many updates."""
    eval_every: int = 50_000
    """Evaluate (and save latest/best checkpoints) every this many updates, and at the end."""
    keep_checkpoints: bool = False
    """Also keep ``checkpoints/update_<N>.pt``, the checkpoint of every evaluation, so any point of the
    learning curve can be evaluated again (on more tasks: hecrl-eval --checkpoint, or
    experiments/diagnostics/reevaluate.py for them all). Tens of MB each for the PPP presets."""
    videos_at: Literal["every", "last"] = "every"
    """Which evaluations record the eval.videos episodes: every one, or only the last (at ``steps``). A
    384 px video episode of 500 steps costs about as much as ten episodes without one on a CPU."""
    probes: bool = True
    """At each evaluation also the offline probes of hecrl_agents.diagnostics on the dataset's validation
    episodes (does V rank states by their steps to the goal? the actor's BC error, Q's action gradient):
    probe_* columns beside the success in the history and the curve. IQL-family agents only."""
    subgoal_steps: int = 50
    """K of the subgoal targets min(i + K, t_goal) (HIQL, EC-SGIQL)."""
    iql: IQLConfig = field(default_factory=IQLConfig)
    """IQL hyperparameters (all agents but ec-diffuser)."""
    eit: EITConfig = field(default_factory=EITConfig)
    """Entity Interaction Transformer sizes (ec-iql, ec-sgiql)."""
    sgiql: SGIQLConfig = field(default_factory=SGIQLConfig)
    """EC-SGIQL: subgoal model and test-time subgoal selection (changeable in hecrl-eval)."""
    ecd: ECDiffuserConfig = field(default_factory=ECDiffuserConfig)
    """EC-Diffuser hyperparameters."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Evaluation settings."""
    data: DataConfig = field(default_factory=DataConfig)
    """Dataset storage while training (RAM or memory-mapped)."""


# The paper's hyperparameters per (environment, agent): only what differs from the defaults above.
# Test-time subgoal selection (N, T_sg, R, num_subgoals) per environment: ../shared/spec/agents.md 5.4.
_PPP = {"steps": 2_501_000, "iql.alpha": 0.1, "eval.episodes": 100}
_STACK = {"steps": 3_001_000, "iql.alpha": 0.05, "eval.episodes": 200}
_IMAGE_PPP = {
    "steps": 2_501_000,
    "iql.alpha": 0.2,
    "eval.episodes": 100,
    "eit.views": 2,
    "eit.particle_split": True,
    "sgiql.awr_loss": "chamfer",
    "eval_every": 250_000,
}
_IMAGE_SCENE = {
    "steps": 1_501_000,
    "iql.alpha": 0.3,
    "eit.particle_split": True,
    "sgiql.awr_loss": "chamfer",
    "sgiql.num_samples": 64,
    "sgiql.subgoal_interval": 50,
    "sgiql.reachability_threshold": -25.0,
    "sgiql.num_subgoals": 16,
    "eval_every": 250_000,
    "eval.episodes": 250,  # 50 per task (hecrl-eval cycles the env's five tasks)
}
# Scene from the entity state (not in the paper): the image settings without the particle-only keys.
_STATE_SCENE = {k: v for k, v in _IMAGE_SCENE.items() if k not in ("eit.particle_split", "sgiql.awr_loss")}
_IMAGE_TETRIS = {
    "steps": 1_001_000,
    "iql.alpha": 0.1,
    "eit.particle_split": True,
    "sgiql.awr_loss": "chamfer",
    "sgiql.num_samples": 64,
    "sgiql.reachability_threshold": -20.0,
    "eval.episodes": 100,
    "eval_every": 250_000,
}
_AWR = {"agent": "ec-sgiql", "sgiql.generator": "awr"}


def _flat(image_preset: dict) -> dict:
    """An image preset without the entity-only keys (for GCIQL / HIQL on flat VQ-VAE latents)."""
    return {k: v for k, v in image_preset.items() if not k.startswith(("eit.", "sgiql."))}


PRESETS: dict[str, dict] = {
    "ppp-cube-state/gciql": {"agent": "gciql", **_PPP},
    "ppp-cube-state/hiql": {"agent": "hiql", **_PPP},
    "ppp-cube-state/ec-iql": {"agent": "ec-iql", **_PPP},
    "ppp-cube-state/ec-sgiql": {"agent": "ec-sgiql", **_PPP},
    "ppp-cube-state/ec-sgiql-awr": {**_AWR, **_PPP},
    "ppp-cube-state/ec-diffuser": {
        "agent": "ec-diffuser",
        "steps": 500_000,
        "batch_size": 64,
        "eval.episodes": 100,
    },
    "stack-cube-state/gciql": {"agent": "gciql", **_STACK},
    "stack-cube-state/hiql": {"agent": "hiql", **_STACK, "iql.alpha": 0.2},
    "stack-cube-state/ec-iql": {"agent": "ec-iql", **_STACK},
    "stack-cube-state/ec-sgiql": {"agent": "ec-sgiql", **_STACK},
    "stack-cube-state/ec-sgiql-awr": {**_AWR, **_STACK},
    "stack-cube-state/ec-diffuser": {
        "agent": "ec-diffuser",
        "steps": 500_000,
        "batch_size": 64,
        "eval.episodes": 200,
    },
    # Image settings train on DLP latent datasets (entity arrays of particles).
    "ppp-cube-image/ec-sgiql": {"agent": "ec-sgiql", **_IMAGE_PPP},
    "ppp-cube-image/ec-sgiql-awr": {**_AWR, **_IMAGE_PPP},
    "ppp-cube-image/ec-iql": {"agent": "ec-iql", **_IMAGE_PPP},
    # Flat baselines on VQ-VAE latent datasets (one vector of views x 1024).
    "ppp-cube-image/gciql": {"agent": "gciql", **_flat(_IMAGE_PPP), "iql.alpha": 0.2},
    "ppp-cube-image/hiql": {"agent": "hiql", **_flat(_IMAGE_PPP), "iql.alpha": 0.3},
    "scene-image/ec-sgiql": {"agent": "ec-sgiql", **_IMAGE_SCENE},
    "scene-image/ec-iql": {"agent": "ec-iql", **_IMAGE_SCENE},
    "scene-image/gciql": {"agent": "gciql", **_flat(_IMAGE_SCENE), "iql.alpha": 0.2},
    "scene-image/hiql": {
        "agent": "hiql",
        **_flat(_IMAGE_SCENE),
        "iql.alpha": 0.4,
        "iql.subgoal_steps": 50,
        "iql.num_subgoals": 16,
    },
    "scene-state/gciql": {"agent": "gciql", **_flat(_STATE_SCENE), "iql.alpha": 0.2},
    "scene-state/ec-iql": {"agent": "ec-iql", **_STATE_SCENE},
    "scene-state/ec-sgiql": {"agent": "ec-sgiql", **_STATE_SCENE},
    "push-tetris-image/ec-iql": {"agent": "ec-iql", **_IMAGE_TETRIS},
    "push-tetris-image/gciql": {"agent": "gciql", **_flat(_IMAGE_TETRIS)},
    "push-tetris-image/hiql": {"agent": "hiql", **_flat(_IMAGE_TETRIS)},
    "scene-image/ec-sgiql-awr": {**_AWR, **_IMAGE_SCENE},
    "push-tetris-image/ec-sgiql": {"agent": "ec-sgiql", **_IMAGE_TETRIS},
    "push-tetris-image/ec-sgiql-awr": {**_AWR, **_IMAGE_TETRIS},
    # Short CPU runs for the README and smoke tests (not paper settings).
    "smoke/gciql": {
        "agent": "gciql",
        "steps": 1_000,
        "batch_size": 256,
        "eval_every": 500,
        "log_every": 100,
        "eval.episodes": 2,
        "eval.max_steps": 200,
        "eval.videos": 1,
    },
    "smoke/ec-sgiql": {
        "agent": "ec-sgiql",
        "steps": 300,
        "batch_size": 128,
        "eval_every": 300,
        "log_every": 50,
        "sgiql.num_samples": 32,
        "sgiql.diffuser.layers": 4,
        "eval.episodes": 2,
        "eval.max_steps": 100,
        "eval.videos": 1,
    },
}


class ConfigError(ValueError):
    """A config key or value that does not fit TrainConfig."""


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def all_keys(cls=TrainConfig, prefix: str = "") -> list[str]:
    keys = []
    hints = typing.get_type_hints(cls)
    for name in _fields(cls):
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            keys += all_keys(kind, f"{prefix}{name}.")
        else:
            keys.append(prefix + name)
    return keys


def _convert(value, kind, key: str):
    origin = typing.get_origin(kind)
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    if origin is Literal:
        if value in args:
            return value
        raise ConfigError(f"{key}={value!r} is not one of {tuple(args)}")
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return _convert(value, args[0], key)
    try:
        if kind is bool:
            if isinstance(value, str):
                if value.lower() in ("true", "1", "yes"):
                    return True
                if value.lower() in ("false", "0", "no"):
                    return False
                raise ValueError(value)
            return bool(value)
        if kind is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(str(value).replace("_", "")) if isinstance(value, str) else int(value)
        if kind is float:
            return float(value)
        if kind is str:
            return str(value)
    except ValueError as error:
        raise ConfigError(f"{key}={value!r} is not a valid {kind.__name__}") from error
    raise ConfigError(f"{key}: cannot set a field of type {kind}")


def set_key(config, key: str, value) -> None:
    """Set a dotted ``key`` on a (nested) config dataclass, converting ``value`` to the field's type."""
    target = config
    parts = key.split(".")
    for i, part in enumerate(parts):
        fields = _fields(type(target))
        if part not in fields:
            close = difflib.get_close_matches(key, all_keys(type(config)), n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown config key {key!r}{hint} (valid keys: hecrl-train --help)")
        kind = typing.get_type_hints(type(target))[part]
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(kind):
                raise ConfigError(
                    f"{key!r} is a group of settings; set one of its keys, e.g. {key}.{_first(kind)}"
                )
            setattr(target, part, _convert(value, kind, key))
        else:
            if not dataclasses.is_dataclass(kind):
                raise ConfigError(f"{'.'.join(parts[: i + 1])!r} is not a group of settings")
            target = getattr(target, part)


def _first(cls) -> str:
    return next(iter(_fields(cls)))


def flatten_keys(mapping: dict, prefix: str = "") -> dict:
    """Nested tables -> dotted keys, as config files and ``--set`` write them: {"eit": {"heads": 4}} ->
    {"eit.heads": 4}."""
    out = {}
    for key, value in mapping.items():
        if isinstance(value, dict):
            out.update(flatten_keys(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def read_file(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    if path.suffix == ".json":
        return flatten_keys(json.loads(path.read_text()))
    if path.suffix == ".toml":
        import tomllib

        return flatten_keys(tomllib.loads(path.read_text()))
    raise ConfigError(f"config file {path}: expected a .toml or .json file")


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value (for example iql.alpha=0.2)")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def build_config(
    file: str | None = None, overrides: list[str] | None = None, base: dict | None = None
) -> TrainConfig:
    """Defaults, then the preset, then ``file``, then ``overrides`` (``key=value`` strings)."""
    layers = [base or {}]
    if file:
        layers.append(read_file(file))
    layers.append(parse_overrides(overrides or []))
    merged: dict = {}
    for layer in layers:
        merged.update(layer)
    config = TrainConfig()
    preset = merged.get("preset")
    if preset is not None:
        if preset not in PRESETS:
            close = difflib.get_close_matches(str(preset), PRESETS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown preset {preset!r}{hint}; presets: {', '.join(PRESETS)}")
        for key, value in PRESETS[preset].items():
            set_key(config, key, value)
    return apply(config, merged)


def apply(config, mapping: dict):
    """Set every dotted key of ``mapping`` on the config dataclass ``config`` (``set_key``); returns it."""
    for key, value in mapping.items():
        set_key(config, key, value)
    return config


def to_dict(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_dict(mapping: dict) -> TrainConfig:
    """The TrainConfig saved by ``to_dict`` (e.g. in a checkpoint). Keys this version no longer has are
    skipped with a warning, so older checkpoints still load."""
    import warnings

    config = TrainConfig()
    for key, value in flatten_keys(mapping).items():
        try:
            set_key(config, key, value)
        except ConfigError as error:
            if not str(error).startswith("unknown config key"):
                raise
            warnings.warn(f"ignoring {key!r} of a saved config: {error}", stacklevel=2)
    return config
