"""Experiment files: the TOML schema, read into dataclasses and checked where it enters.

One file describes one experiment: the env and modality, dataset recipes, the methods (an agent preset
plus dotted-key overrides, as ``hecrl_agents.config.build_config`` takes them), the update budget,
the evaluation protocol and the seeds. ``experiments/README.md`` documents every key with an example;
the docstrings below are the reference. Loading refuses unknown keys, unknown presets and bad values
with the file and table named, and resolves every run to a ``TrainConfig`` (``resolve.py``), so a file
that loads is one the CLIs accept.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

MODALITIES = ("state", "image")
EXTRAS = ("factoredness", "generalisation")
CHECKPOINTS = ("final", "best")
METRICS = ("success", "final_coverage")


class ExperimentError(ValueError):
    """An experiment file that does not fit the schema."""


@dataclass
class CollectRecipe:
    """A dataset collected with the env's scripted policy (hecrl-collect's settings)."""

    episodes: int
    """Training episodes (plus round(val_fraction * episodes) validation episodes)."""
    env: str | None = None
    """Gymnasium ID; default: the experiment's env."""
    obs_type: str | None = None
    """state or pixels; default: state for a state experiment, pixels for an image one."""
    episode_length: int | None = None
    """Steps per episode; default: the collector's own (400 for PPP-Cube)."""
    seed: int = 0
    """Seeds every episode (env and policy)."""
    val_fraction: float = 0.1
    """Validation episodes per training episode."""
    workers: int | None = None
    """Collection processes; default: the job's thread count. The data do not depend on it."""
    env_kwargs: dict = field(default_factory=dict)
    """Extra env constructor arguments (e.g. image_size = 64)."""
    policy_kwargs: dict = field(default_factory=dict)
    """Scripted-policy settings (e.g. p_random_action = 0.05)."""


@dataclass
class EncodedRecipe:
    """A latent dataset: an image encoder trained on a pixel recipe, then that recipe encoded."""

    source: str
    """Name of the pixel recipe (a [datasets.NAME] table with obs_type = pixels)."""
    encoder: dict = field(default_factory=dict)
    """hecrl-train encoder keys (preset, model, steps, dlp.num_particles, ...)."""
    encode_batch_size: int = 64
    """Images per encoder call while encoding the dataset."""
    encode_precision: str = "auto"
    """fp32, bf16 or auto (hecrl-train encode's precision)."""


@dataclass
class Target:
    """One extra env an agent is evaluated on unchanged (compositional generalisation)."""

    env: str
    """Gymnasium ID, e.g. HECRL/PPP-Cube-4-v0."""
    objects: int
    """Object count (the x axis of the generalisation plot)."""
    max_steps: int | None = None
    """Episode limit; default: the env's."""
    num_subgoals: int | None = None
    """Subgoal budget of hierarchical agents on this env; default: the trained one."""
    paper_row: str | None = None
    """The row of the paper's generalisation table this target reproduces."""


@dataclass
class Evaluation:
    """When and how runs are evaluated."""

    every: int
    """Evaluate every this many updates (and at the end): the points of the learning curve."""
    episodes: int = 10
    """Episodes per evaluation."""
    max_steps: int | None = None
    """Steps per episode; default: the env's limit."""
    seed: int = 10_000
    """Episode k resets with seed + k (the same tasks at every evaluation)."""
    videos: int = 1
    """Episodes recorded as mp4 per evaluation."""
    factoredness_pairs: int = 0
    """Random (start, goal) pairs of the factoredness extra (the paper: 400)."""
    object_counts: list[int] = field(default_factory=list)
    """Shorthand for PPP-Cube generalisation targets (limits and subgoal budgets of the spec)."""
    targets: list[Target] = field(default_factory=list)
    """Explicit generalisation targets (e.g. Stack-Cube variants); added to object_counts."""
    extras_checkpoint: str = "final"
    """Which checkpoint the extra evaluations use: final (latest.pt, the paper's) or best."""


@dataclass
class Method:
    """One column of the results: a trained agent, or a test-time variant of another method's runs."""

    label: str | None = None
    """Name shown in tables and plots; default: the table's key."""
    preset: str | None = None
    """hecrl-train preset (e.g. ppp-cube-state/gciql)."""
    dataset: str | None = None
    """Recipe name; default: the experiment's only recipe."""
    updates: int | None = None
    """Gradient updates; default: the experiment's, else the preset's."""
    overrides: dict = field(default_factory=dict)
    """hecrl-train dotted keys applied after the preset and the protocol (iql.alpha = 0.2)."""
    extras: list[str] = field(default_factory=list)
    """Extra evaluations of the final checkpoint: factoredness, generalisation."""
    from_method: str | None = None
    """(TOML key `from`) evaluate the checkpoints of this method's runs instead of training."""
    variant: str | None = None
    """With `from`: an EC-SGIQL test-time variant (ec-iql, max-value, random-sample, ours)."""
    curve: bool = False
    """With `from`: evaluate the variant at every evaluation of the trained run (its own curve on the
    same update axis, one more evaluation each time) instead of once on the final checkpoint. The
    paper's EC-IQL is this: EC-SGIQL's checkpoints with the subgoals off (spec/agents.md, 1)."""
    paper: dict = field(default_factory=dict)
    """Paper table -> method name in the paper's results (main = "EC-SGIQL", ablation = "Ours")."""
    figures: list[str] = field(default_factory=lambda: ["main"])
    """The report's learning-curve figures that draw this method: "main" (the page's headline figure)
    and any other name (a figure of its own, e.g. "diagnosis" for rows that are not the paper's, beside
    the baselines they vary). Presentation only: not part of a run's fingerprint."""


@dataclass
class Paper:
    """Where the paper reports this experiment."""

    row: str | None = None
    """Row of the paper's main / ablation / factoredness tables (e.g. "PPP-Cube-3 (state)")."""
    metric: str = "success"
    """Metric the paper's main number is: success or final_coverage (Push-Tetris)."""


@dataclass
class Experiment:
    """One experiment file."""

    title: str
    """One line: what the experiment shows."""
    env: str
    """Gymnasium ID the agents are trained and evaluated on."""
    modality: str
    """state or image."""
    seeds: list[int]
    """Default seeds of every method (hecrl-sweep --seeds overrides)."""
    evaluation: Evaluation
    """The evaluation protocol."""
    datasets: dict
    """Recipe name -> CollectRecipe or EncodedRecipe."""
    methods: dict
    """Method name -> Method."""
    updates: int | None = None
    """Default gradient updates of every method; default: each preset's."""
    description: str = ""
    """A paragraph for the report page."""
    notes: str = ""
    """Plain words shown with the results (findings, caveats)."""
    publish: bool = True
    """List the experiment in docs/results.md (false for demos such as the quickstart)."""
    paper: Paper = field(default_factory=Paper)
    """Where the paper reports it."""
    path: Path = Path()
    """The file (set on load)."""
    name: str = ""
    """Experiment ID: the path under experiments/ without .toml (set on load)."""


def _hint(key: str, valid) -> str:
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def _check_type(value, kind, where: str):
    """``value`` if it fits the annotation ``kind``, else an ExperimentError naming ``where``."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, __import__("types").UnionType):
        if value is None:
            return None
        return _check_type(value, next(a for a in args if a is not type(None)), where)
    if origin is list or kind is list:
        if not isinstance(value, list):
            raise ExperimentError(f"{where} = {value!r}: expected a list")
        inner = args[0] if args else None
        return [_check_type(v, inner, f"{where}[{i}]") if inner else v for i, v in enumerate(value)]
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, dict):
            raise ExperimentError(f"{where}: expected a table, got {value!r}")
        return parse_table(kind, value, where)
    if kind is dict:
        if not isinstance(value, dict):
            raise ExperimentError(f"{where} = {value!r}: expected a table")
        return value
    ok = {
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        bool: isinstance(value, bool),
        str: isinstance(value, str),
    }.get(kind)
    if ok is None:
        raise TypeError(f"schema field of unsupported type {kind}")
    if not ok:
        raise ExperimentError(f"{where} = {value!r}: expected {kind.__name__}")
    return float(value) if kind is float else value


def parse_table(cls, table: dict, where: str, renames: dict | None = None):
    """The dataclass ``cls`` from a TOML table: unknown keys and missing required ones are errors."""
    renames = renames or {}
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("path", "name")}
    accepted = {renames.get(name, name): name for name in fields}
    values = {}
    for key, value in table.items():
        if key not in accepted:
            raise ExperimentError(
                f"{where}: unknown key {key!r}{_hint(key, accepted)} (keys: {', '.join(accepted)})"
            )
        name = accepted[key]
        values[name] = _check_type(value, hints[name], f"{where}.{key}")
    required = [
        key
        for key, name in accepted.items()
        if fields[name].default is dataclasses.MISSING
        and fields[name].default_factory is dataclasses.MISSING
        and name not in values
    ]
    if required:
        raise ExperimentError(f"{where}: missing required key(s) {', '.join(required)}")
    return cls(**values)


def experiment_name(path: Path) -> str:
    """``cpu/ppp-cube-1-state`` for ``.../experiments/cpu/ppp-cube-1-state.toml``; else the stem."""
    parts = path.resolve().with_suffix("").parts
    if "experiments" in parts:
        index = len(parts) - 1 - parts[::-1].index("experiments")
        return "/".join(parts[index + 1 :])
    return path.stem


def read_experiment(path: str | Path) -> Experiment:
    """Parse and type-check one experiment file (cross-checks and configs: ``resolve.load_experiment``)."""
    path = Path(path)
    if not path.is_file():
        raise ExperimentError(f"experiment file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ExperimentError(f"{path}: not valid TOML ({error})") from error
    where = str(path)
    datasets = data.pop("datasets", None)
    methods = data.pop("methods", None)
    if not isinstance(datasets, dict) or not datasets:
        raise ExperimentError(f"{where}: needs at least one [datasets.NAME] table (a dataset recipe)")
    if not isinstance(methods, dict) or not methods:
        raise ExperimentError(f"{where}: needs at least one [methods.NAME] table")
    recipes = {}
    for name, table in datasets.items():
        if not isinstance(table, dict):
            raise ExperimentError(f"{where}: datasets.{name} must be a table")
        kind = EncodedRecipe if "source" in table else CollectRecipe
        recipes[name] = parse_table(kind, table, f"{where} [datasets.{name}]")
    parsed_methods = {}
    for name, table in methods.items():
        if not isinstance(table, dict):
            raise ExperimentError(f"{where}: methods.{name} must be a table")
        parsed_methods[name] = parse_table(
            Method, table, f"{where} [methods.{name}]", renames={"from_method": "from"}
        )
    experiment = parse_table(Experiment, {**data, "datasets": {}, "methods": {}}, where)
    experiment.datasets, experiment.methods = recipes, parsed_methods
    experiment.path, experiment.name = path, experiment_name(path)
    return experiment
