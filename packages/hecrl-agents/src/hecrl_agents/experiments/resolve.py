"""From an experiment file to runs: cross-checks, TrainConfigs, paths and fingerprints.

``load_experiment`` reads a file (``schema.py``) and checks what a schema cannot: that recipes and
methods refer to each other correctly, that each method's extras fit its agent, that the paper rows it
names exist, and that every (method, seed) resolves through ``build_config`` to a TrainConfig that
hecrl-train would accept. Paths: a run lives in ``RUNS/<experiment>/<method>/seed_<s>``, a recipe's
data in ``DATASETS/<recipe>-<hash of its settings>`` (so experiments with the same recipe share it),
a run's small outputs in ``RESULTS/<experiment>/<method>/seed_<s>.{json,csv}``.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from hecrl_agents.config import (
    ENTITY_AGENTS,
    ConfigError,
    TrainConfig,
    build_config,
    config_from_dict,
    flatten_keys,  # nested tables -> dotted keys, as config files
    to_dict,
)
from hecrl_agents.experiments.paper import PAPER_TABLES, PaperResults, find_paper_csv
from hecrl_agents.experiments.schema import (
    CHECKPOINTS,
    EXTRAS,
    METRICS,
    MODALITIES,
    CollectRecipe,
    EncodedRecipe,
    Experiment,
    ExperimentError,
    Method,
    Target,
    read_experiment,
)

SUBGOAL_AGENTS = ("hiql", "ec-sgiql")  # agents whose first subgoal the factoredness extra measures
VARIANTS = ("ours", "max-value", "random-sample", "ec-iql")  # hecrl_agents.evaluate.VARIANTS
FIGURE_NAME = re.compile(r"[a-z0-9][a-z0-9-]*")  # a method's learning-curve figures: curve[-NAME].png
# TrainConfig keys that do not change what a run computes (left out of its fingerprint); the matmul
# precision, like compiling, is the machine's choice (hecrl_agents.precision) and changes only rounding
# (videos_at and keep_checkpoints change no metric)
MACHINE_KEYS = ("dataset", "out", "device", "compile", "log_every", "videos_at", "keep_checkpoints")
PRECISION_KEYS = ("iql", "ecd")  # sections whose ``precision`` is left out too
# The subgoal budgets (num_subgoals) follow the episode limit when left None, since 2026-12-16; they
# were 32. Only HIQL reads iql.num_subgoals and only EC-SGIQL sgiql.num_subgoals, so for every other
# agent None is hashed as 32: their results, unchanged by it, stay current.
UNREAD_SUBGOAL_BUDGETS = {"iql": "hiql", "sgiql": "ec-sgiql"}


@dataclass
class Run:
    """One (trained method, seed): its TrainConfig and the methods evaluated from its checkpoints."""

    method: str
    seed: int
    config: TrainConfig
    run_dir: Path
    recipe: str
    derived: list[str] = field(default_factory=list)


def load_experiment(path: str | Path) -> Experiment:
    """Read, type-check and cross-check an experiment file (every run resolved once)."""
    experiment = read_experiment(path)
    check_experiment(experiment)
    return experiment


def _fail(experiment: Experiment, where: str, message: str) -> None:
    raise ExperimentError(f"{experiment.path} [{where}]: {message}")


def _hash(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:12]


# ----- recipes -----
def recipe_env(experiment: Experiment, recipe: CollectRecipe) -> str:
    return recipe.env or experiment.env


def recipe_obs_type(experiment: Experiment, recipe: CollectRecipe) -> str:
    return recipe.obs_type or ("pixels" if experiment.modality == "image" else "state")


def recipe_fingerprint(experiment: Experiment, name: str) -> str:
    """A hash of everything that decides a recipe's data (not the worker count)."""
    recipe = experiment.datasets[name]
    if isinstance(recipe, EncodedRecipe):
        settings = {**dataclasses.asdict(recipe), "source": recipe_fingerprint(experiment, recipe.source)}
    else:
        settings = dataclasses.asdict(recipe)
        settings.pop("workers")
        settings.update(env=recipe_env(experiment, recipe), obs_type=recipe_obs_type(experiment, recipe))
    return _hash(settings)


def recipe_dir(experiment: Experiment, name: str, datasets_dir: str | Path) -> Path:
    return Path(datasets_dir) / f"{name}-{recipe_fingerprint(experiment, name)}"


def training_dataset(experiment: Experiment, name: str, datasets_dir: str | Path) -> Path:
    """The directory a method of recipe ``name`` trains on (the latent dataset for encoded recipes)."""
    root = recipe_dir(experiment, name, datasets_dir)
    return root / "latent" if isinstance(experiment.datasets[name], EncodedRecipe) else root


def encoder_overrides(recipe: EncodedRecipe) -> list[str]:
    """The recipe's encoder table as hecrl-train encoder ``key=value`` strings."""
    out = []
    for key, value in flatten_keys(recipe.encoder).items():
        if isinstance(value, bool):
            value = str(value).lower()
        elif isinstance(value, list):
            value = ",".join(str(v) for v in value)
        out.append(f"{key}={value}")
    return out


# ----- methods -----
def method_recipe(experiment: Experiment, name: str) -> str:
    method = experiment.methods[name]
    if method.from_method:
        return method_recipe(experiment, method.from_method)
    if method.dataset:
        return method.dataset
    if len(experiment.datasets) > 1:
        _fail(experiment, f"methods.{name}", f"name its dataset (one of {', '.join(experiment.datasets)})")
    return next(iter(experiment.datasets))


def trained_methods(experiment: Experiment) -> list[str]:
    return [name for name, method in experiment.methods.items() if not method.from_method]


def derived_methods(experiment: Experiment, base: str) -> list[str]:
    return [name for name, method in experiment.methods.items() if method.from_method == base]


def train_config(
    experiment: Experiment,
    name: str,
    seed: int,
    dataset: str | Path = "DATASET",
    out: str | Path = "RUN",
    device: str = "cpu",
) -> TrainConfig:
    """The TrainConfig of (method ``name``, ``seed``): preset, then the protocol, then the overrides."""
    method = experiment.methods[name]
    evaluation = experiment.evaluation
    base: dict = {"preset": method.preset} if method.preset else {}
    base.update(dataset=str(dataset), out=str(out), seed=seed, device=device, eval_every=evaluation.every)
    updates = method.updates or experiment.updates
    if updates:
        base["steps"] = updates
    base.update(
        {"eval.episodes": evaluation.episodes, "eval.seed": evaluation.seed, "eval.videos": evaluation.videos}
    )
    if evaluation.max_steps is not None:
        base["eval.max_steps"] = evaluation.max_steps
    base.update(flatten_keys(method.overrides))
    try:
        config = build_config(base=base)
        config.sgiql.check()
    except (ConfigError, ValueError) as error:
        raise ExperimentError(f"{experiment.path} [methods.{name}]: {error}") from error
    if config.agent == "ec-sgiql" and not config.sgiql.train_agent:
        _fail(experiment, f"methods.{name}", "sgiql.train_agent = false trains nothing that can be evaluated")
    return config


def fingerprint(experiment: Experiment, run: Run, config: dict | None = None) -> str:
    """What decides a run's results: its config (not paths or device), recipe, protocol and extras.
    ``config``: a result's saved settings (a dict, as written) in place of the run's."""
    config = copy.deepcopy(to_dict(run.config) if config is None else config)
    config = {k: v for k, v in config.items() if k not in MACHINE_KEYS}
    for section in PRECISION_KEYS:
        config[section] = {k: v for k, v in config[section].items() if k != "precision"}
    for section, agent in UNREAD_SUBGOAL_BUDGETS.items():
        if config["agent"] != agent and config[section]["num_subgoals"] is None:
            config[section]["num_subgoals"] = 32  # hashed as before the budget followed the episode limit
    methods = {m: dataclasses.asdict(experiment.methods[m]) for m in [run.method, *run.derived]}
    for method in methods.values():
        method.pop("label")
        method.pop("paper")
        method.pop("figures")
        if not method["curve"]:
            method.pop("curve")  # hashed only when set: results from before the key stay current
    evaluation = dataclasses.asdict(experiment.evaluation)
    return _hash([config, recipe_fingerprint(experiment, run.recipe), methods, evaluation])


def is_current(experiment: Experiment, run: Run, result: dict) -> bool:
    """Whether a written result is what ``run`` would compute now. Its fingerprint is ``run``'s; or a
    setting was added since (hashed, it changes every fingerprint): then the result was current when
    written (its fingerprint is that of its own saved settings under this protocol) and those settings,
    read back through this version's TrainConfig (an added setting takes its default, the behaviour
    before it existed), fingerprint as ``run``'s."""
    wanted = fingerprint(experiment, run)
    written = result.get("fingerprint")
    if written == wanted:
        return True
    saved = result.get("config")
    if not isinstance(saved, dict):
        return False
    try:
        if written != fingerprint(experiment, run, saved):
            return False  # the protocol, recipe or method changed since
        read_back = dataclasses.replace(run, config=config_from_dict(saved))
    except (ConfigError, KeyError, TypeError, ValueError):
        return False  # settings this version no longer reads
    return fingerprint(experiment, read_back) == wanted


def plan_runs(
    experiment: Experiment,
    seeds: list[int] | None = None,
    runs_dir: str | Path = "runs",
    datasets_dir: str | Path | None = None,
    device: str = "cpu",
    methods: list[str] | None = None,
) -> list[Run]:
    """Every (trained method, seed) of the experiment, with configs pointing at real paths."""
    seeds = list(experiment.seeds if seeds is None else seeds)
    datasets_dir = Path(runs_dir) / "datasets" if datasets_dir is None else Path(datasets_dir)
    chosen = trained_methods(experiment)
    if methods:
        unknown = [m for m in methods if m not in experiment.methods]
        if unknown:
            raise ExperimentError(
                f"{experiment.path}: no method(s) {', '.join(unknown)}; "
                f"methods: {', '.join(experiment.methods)}"
            )
        wanted = {experiment.methods[m].from_method or m for m in methods}
        chosen = [m for m in chosen if m in wanted]
    runs = []
    for name in chosen:
        recipe = method_recipe(experiment, name)
        for seed in seeds:
            run_dir = Path(runs_dir) / experiment.name / name / f"seed_{seed}"
            dataset = training_dataset(experiment, recipe, datasets_dir)
            config = train_config(experiment, name, seed, dataset, run_dir, device)
            runs.append(Run(name, seed, config, run_dir, recipe, derived_methods(experiment, name)))
    return runs


def generalisation_targets(experiment: Experiment) -> list[Target]:
    """object_counts (PPP-Cube limits and budgets of the spec) followed by the explicit targets."""
    from hecrl_agents.generalisation import CUBE_SWEEP, sweep_env_id

    targets = []
    for n in experiment.evaluation.object_counts:
        if n not in CUBE_SWEEP:
            _fail(experiment, "evaluation", f"object_counts: {n} is not one of {sorted(CUBE_SWEEP)}")
        try:
            env = sweep_env_id(experiment.env, n)
        except ValueError as error:
            _fail(experiment, "evaluation", f"object_counts: {error}; list explicit [[evaluation.targets]]")
        max_steps, num_subgoals = CUBE_SWEEP[n]
        targets.append(Target(env=env, objects=n, max_steps=max_steps, num_subgoals=num_subgoals))
    return targets + list(experiment.evaluation.targets)


# ----- checks -----
def check_experiment(experiment: Experiment) -> None:
    """Everything a schema cannot check; raises ExperimentError naming the table."""
    ev = experiment.evaluation
    if experiment.modality not in MODALITIES:
        _fail(experiment, "top", f"modality = {experiment.modality!r}: expected one of {MODALITIES}")
    if experiment.paper.metric not in METRICS:
        _fail(experiment, "paper", f"metric = {experiment.paper.metric!r}: expected one of {METRICS}")
    if not experiment.seeds or len(set(experiment.seeds)) != len(experiment.seeds):
        _fail(experiment, "top", f"seeds = {experiment.seeds}: expected distinct integers")
    if ev.every < 1 or ev.episodes < 1 or ev.videos < 0 or ev.factoredness_pairs < 0:
        _fail(experiment, "evaluation", "every and episodes must be >= 1, videos and factoredness_pairs >= 0")
    if ev.extras_checkpoint not in CHECKPOINTS:
        _fail(experiment, "evaluation", f"extras_checkpoint = {ev.extras_checkpoint!r}: one of {CHECKPOINTS}")
    for name, recipe in experiment.datasets.items():
        _check_recipe(experiment, name, recipe)
    targets = generalisation_targets(experiment)
    for name, method in experiment.methods.items():
        _check_method(experiment, name, method, targets)
    _check_paper_rows(experiment, targets)


def _check_recipe(experiment: Experiment, name: str, recipe) -> None:
    where = f"datasets.{name}"
    if isinstance(recipe, CollectRecipe):
        import gymnasium as gym

        from hecrl_data.envs import qualified_env_id

        if recipe.episodes < 1:
            _fail(experiment, where, f"episodes = {recipe.episodes}: expected >= 1")
        if recipe_obs_type(experiment, recipe) not in ("state", "pixels"):
            _fail(experiment, where, f"obs_type = {recipe.obs_type!r}: expected state or pixels")
        if not 0.0 <= recipe.val_fraction < 1.0:
            _fail(experiment, where, f"val_fraction = {recipe.val_fraction}: expected a value in [0, 1)")
        try:
            qualified_env_id(recipe_env(experiment, recipe))
        except (gym.error.Error, ImportError, ValueError) as error:
            _fail(experiment, where, f"env: {error}")
        return
    source = experiment.datasets.get(recipe.source)
    if not isinstance(source, CollectRecipe) or recipe_obs_type(experiment, source) != "pixels":
        _fail(experiment, where, f"source = {recipe.source!r} must name a recipe with obs_type = pixels")
    from hecrl_agents.encoders.config import build_encoder_config

    try:
        build_encoder_config(None, [*encoder_overrides(recipe), "dataset=SOURCE"])
    except ConfigError as error:
        _fail(experiment, f"{where}.encoder", str(error))
    if recipe.encode_precision not in ("fp32", "bf16", "auto"):
        _fail(experiment, where, f"encode_precision = {recipe.encode_precision!r}: fp32, bf16 or auto")


def _encoder_model(experiment: Experiment, recipe_name: str) -> str | None:
    recipe = experiment.datasets[recipe_name]
    if not isinstance(recipe, EncodedRecipe):
        return None
    from hecrl_agents.encoders.config import build_encoder_config

    return build_encoder_config(None, [*encoder_overrides(recipe), "dataset=SOURCE"])[0].model


def _check_method(experiment: Experiment, name: str, method: Method, targets: list[Target]) -> None:
    where = f"methods.{name}"
    bad_figures = [f for f in method.figures if not FIGURE_NAME.fullmatch(str(f))]
    if bad_figures:
        _fail(experiment, where, f"figures {bad_figures}: names of lowercase letters, digits and '-'")
    unknown = [e for e in method.extras if e not in EXTRAS]
    if unknown:
        _fail(experiment, where, f"extras {unknown}: expected some of {EXTRAS}")
    bad_tables = [t for t in method.paper if t not in PAPER_TABLES]
    if bad_tables:
        _fail(experiment, where, f"paper tables {bad_tables}: expected some of {PAPER_TABLES}")
    if method.from_method:
        base = experiment.methods.get(method.from_method)
        if base is None or base.from_method:
            _fail(experiment, where, f"from = {method.from_method!r} must name a trained method of this file")
        for key in ("preset", "dataset", "updates"):
            if getattr(method, key) is not None:
                _fail(
                    experiment,
                    where,
                    f"{key} is set by the method it is evaluated from ({method.from_method})",
                )
        if method.overrides:
            _fail(experiment, where, "a method evaluated `from` another has no overrides of its own")
        if method.variant not in VARIANTS:
            _fail(experiment, where, f"variant = {method.variant!r}: expected one of {VARIANTS}")
        config = train_config(experiment, method.from_method, experiment.seeds[0])
        if config.agent != "ec-sgiql":
            _fail(
                experiment, where, f"variants need an EC-SGIQL method; {method.from_method} is {config.agent}"
            )
        if config.sgiql.generator == "awr" and method.variant in ("max-value", "random-sample"):
            _fail(experiment, where, f"variant {method.variant} selects among diffusion samples; AWR has one")
        agent = "ec-iql" if method.variant == "ec-iql" else "ec-sgiql"
        recipe = method_recipe(experiment, method.from_method)
    else:
        if method.variant is not None:
            _fail(experiment, where, "variant needs from = METHOD (the trained method it evaluates)")
        if method.curve:
            _fail(experiment, where, "curve = true needs from = METHOD (the trained method it evaluates)")
        recipe = method_recipe(experiment, name)
        if recipe not in experiment.datasets:
            _fail(experiment, where, f"dataset = {recipe!r}: recipes are {', '.join(experiment.datasets)}")
        agent = train_config(experiment, name, experiment.seeds[0]).agent
        model = _encoder_model(experiment, recipe)
        pixels = model is None and recipe_obs_type(experiment, experiment.datasets[recipe]) == "pixels"
        if pixels:
            _fail(
                experiment,
                where,
                f"dataset {recipe!r} holds pixels: train on an encoded recipe (source = ...)",
            )
        wanted = "dlp" if agent in ENTITY_AGENTS else "vqvae"
        if model is not None and model != wanted:
            _fail(
                experiment,
                where,
                f"agent {agent} trains on {wanted} latents; recipe {recipe!r} makes {model}",
            )
    encoded = isinstance(experiment.datasets[recipe], EncodedRecipe)
    if method.extras and encoded:
        _fail(experiment, where, "factoredness and generalisation extras work on state runs only")
    if "factoredness" in method.extras:
        if experiment.evaluation.factoredness_pairs < 1:
            _fail(experiment, where, "extras has factoredness but [evaluation] factoredness_pairs is 0")
        if agent not in SUBGOAL_AGENTS:
            _fail(experiment, where, f"factoredness needs subgoals (hiql or ec-sgiql), not {agent}")
    if "generalisation" in method.extras:
        if not targets:
            _fail(
                experiment, where, "extras has generalisation but [evaluation] lists no object_counts/targets"
            )
        if agent not in ENTITY_AGENTS:
            _fail(experiment, where, f"generalisation over object counts needs an entity agent, not {agent}")


def _check_paper_rows(experiment: Experiment, targets: list[Target]) -> None:
    csv = find_paper_csv(experiment.path)
    if csv is None:
        return
    paper = PaperResults.read(csv)
    for name, method in experiment.methods.items():
        for table, paper_method in method.paper.items():
            rows = (
                [t.paper_row for t in targets if t.paper_row]
                if table == "generalisation"
                else [experiment.paper.row]
            )
            for row in rows:
                if paper.get(table, row, paper_method) is None:
                    _fail(
                        experiment,
                        f"methods.{name}",
                        f"paper.{table} = {paper_method!r}: {csv} has no "
                        f"({table}, {row!r}, {paper_method!r}) row",
                    )
