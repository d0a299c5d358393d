"""A sweep: every (method, seed) of an experiment, its datasets made first, finished runs skipped.

``run_sweep(SweepConfig(...))`` plans the runs (``resolve.plan_runs``), skips those whose results
already exist with the same fingerprint (settings, recipe, protocol; ``rerun`` redoes them), makes
each recipe's data once (one data job per recipe, before any training job), then trains and
evaluates the rest on the chosen launcher. An interrupted run resumes from its ``latest.pt`` the next
time. Threads: ``jobs x threads`` never exceeds the cores given (default: one job on all cores).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from hecrl_agents.experiments import resolve
from hecrl_agents.experiments.jobs import JobSpec
from hecrl_agents.experiments.launchers import (
    LocalLauncher,
    Outcome,
    RayConfig,
    RayLauncher,
    SlurmConfig,
    SubmititLauncher,
    say,
)
from hecrl_agents.experiments.results import read_result, result_paths
from hecrl_agents.experiments.schema import ExperimentError


@dataclass
class SweepConfig:
    """Run an experiment file: collect its datasets once, then train and evaluate every (method, seed)."""

    experiment: str
    """The experiment file (experiments/...toml)."""
    seeds: str | None = None
    """Comma-separated seeds, e.g. 0,1,2; default: the file's seeds."""
    methods: str | None = None
    """Comma-separated method names to run; default: all (a variant brings its trained method)."""
    launcher: Literal["local", "slurm", "ray"] = "local"
    """local processes, SLURM through submitit (hecrl-agents[slurm]) or Ray (hecrl-agents[ray])."""
    jobs: int | None = None
    """Jobs at a time; default: local one per core (at most one per run; measured faster than one job
    with every thread), ray 1, slurm no limit."""
    threads: int | None = None
    """Torch threads per job; default: cores // jobs (slurm: 8)."""
    runs_dir: str = "runs"
    """Run directories (checkpoints, videos, logs): runs/<experiment>/<method>/seed_<s>."""
    datasets_dir: str | None = None
    """Recipe datasets, shared by experiments with the same recipe; default: <runs_dir>/datasets."""
    results_dir: str = "results"
    """Per-run metrics JSON and curve CSV: results/<experiment>/<method>/seed_<s>.{json,csv}."""
    device: str = "cpu"
    """cpu or cuda, for every job."""
    keep_checkpoints: bool = False
    """Keep every evaluation's checkpoint (RUN/checkpoints/update_<N>.pt) beside latest.pt, to evaluate any
    point of a curve again later (experiments/diagnostics/reevaluate.py); changes no result."""
    rerun: bool = False
    """Redo runs whose results already exist, and partial results whose checkpoints are gone (those are
    otherwise kept: a fresh clone has results/ but not runs/); an existing run directory still resumes."""
    dry_run: bool = False
    """List the jobs and which are finished, run nothing."""
    report: bool = False
    """Afterwards write the experiment's report page (as hecrl-report does)."""
    pages_dir: str = "docs/results"
    """Where --report writes the page and its plots."""
    slurm: SlurmConfig = field(default_factory=SlurmConfig)
    """--launcher slurm settings."""
    ray: RayConfig = field(default_factory=RayConfig)
    """--launcher ray settings."""


@dataclass
class SweepOutcome:
    """What a sweep did."""

    planned: list[str]
    skipped: list[str]
    outcomes: list[Outcome]

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if not o.ok]


def available_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def parse_list(text: str | None, kind=str, what: str = "list") -> list | None:
    if text is None:
        return None
    items = [item.strip() for item in str(text).split(",") if item.strip()]
    try:
        return [kind(item) for item in items]
    except ValueError as error:
        raise ExperimentError(f"--{what} {text!r}: expected comma-separated {kind.__name__}s") from error


def jobs_and_threads(
    config: SweepConfig, cores: int | None = None, runs: int | None = None
) -> tuple[int | None, int]:
    """(concurrent jobs, threads per job) from the flags, the cores available and the ``runs`` to do.

    With neither flag, one 1-thread job per core (at most one per run, the rest of the cores as threads):
    on the 2-core CPU two 1-thread jobs made 1.49x (GCIQL) and 1.32x (EC-IQL) the updates per second of
    one 2-thread job (benchmarks/bench_sweep_throughput.py, docs/benchmarks.md)."""
    cores = cores or available_cores()
    for name in ("jobs", "threads"):
        value = getattr(config, name)
        if value is not None and value < 1:
            raise ExperimentError(f"--{name} {value}: expected >= 1")
    if config.launcher == "slurm":
        return config.jobs, config.threads or 8
    if config.jobs is None and config.threads is None:
        jobs = max(1, min(cores, runs or cores)) if config.launcher == "local" else 1
        return jobs, max(1, cores // jobs)
    if config.threads is None:
        return config.jobs, max(1, cores // config.jobs)
    jobs = config.jobs or max(1, cores // config.threads)
    if jobs * config.threads > cores:
        say(
            f"warning: {jobs} jobs x {config.threads} threads > {cores} cores: jobs will slow each other down"
        )
    return jobs, config.threads


def is_finished(experiment, run: resolve.Run, results_dir: str | Path) -> bool:
    """True when every method of ``run`` has a finished result that is current (``resolve.is_current``)."""
    for method in [run.method, *run.derived]:
        path, _ = result_paths(results_dir, experiment.name, method, run.seed)
        if not path.is_file():
            return False
        result = read_result(path)
        if not result.get("done") or not resolve.is_current(experiment, run, result):
            return False
    return True


def stranded_updates(experiment, run: resolve.Run, results_dir: str | Path) -> int | None:
    """The updates a partial result of ``run`` holds when its run directory has no checkpoint to resume
    them from (a fresh clone or machine: results/ is committed, runs/ is not), else None. Running it
    would start again from update 0 and overwrite that result with shorter ones as it goes."""
    path, _ = result_paths(results_dir, experiment.name, run.method, run.seed)
    if not path.is_file() or (run.run_dir / "checkpoints" / "latest.pt").is_file():
        return None
    result = read_result(path)
    updates = (result.get("budget") or {}).get("updates") or 0
    return None if result.get("done") or not updates else int(updates)


def describe(experiment, runs: list[resolve.Run]) -> dict:
    """The resolved sweep, for --print-config."""
    return {
        "experiment": experiment.name,
        "file": str(experiment.path),
        "datasets": {name: dataclasses.asdict(recipe) for name, recipe in experiment.datasets.items()},
        "runs": [
            {
                "method": run.method,
                "seed": run.seed,
                "also_evaluates": run.derived,
                "run_dir": str(run.run_dir),
                "config": dataclasses.asdict(run.config),
            }
            for run in runs
        ],
    }


def make_launcher(config: SweepConfig, jobs: int | None, threads: int, jobs_dir: Path):
    if config.launcher == "local":
        return LocalLauncher(jobs or 1, jobs_dir)
    if config.launcher == "slurm":
        return SubmititLauncher(jobs, threads, jobs_dir / "submitit", config.slurm)
    return RayLauncher(jobs or 1, threads, config.ray)


def plan(config: SweepConfig) -> tuple:
    """(experiment, runs, datasets_dir) of a sweep: the file loaded and every (method, seed) resolved."""
    experiment = resolve.load_experiment(config.experiment)
    datasets_dir = config.datasets_dir or str(Path(config.runs_dir) / "datasets")
    runs = resolve.plan_runs(
        experiment,
        parse_list(config.seeds, int, "seeds"),
        config.runs_dir,
        datasets_dir,
        config.device,
        parse_list(config.methods, str, "methods"),
    )
    return experiment, runs, datasets_dir


def describe_sweep(config: SweepConfig) -> dict:
    """The resolved sweep (every run's TrainConfig), for --print-config."""
    experiment, runs, _ = plan(config)
    return describe(experiment, runs)


def run_sweep(config: SweepConfig) -> SweepOutcome:
    """Plan, skip what is finished, make the data, then train and evaluate the rest."""
    from hecrl_agents.experiments.datasets import is_complete

    experiment, runs, datasets_dir = plan(config)
    finished = [] if config.rerun else [r for r in runs if is_finished(experiment, r, config.results_dir)]
    stranded = {r.run_dir: stranded_updates(experiment, r, config.results_dir) for r in runs}
    if config.rerun:
        stranded = {}
    kept = [r for r in runs if r not in finished and stranded.get(r.run_dir)]
    pending = [r for r in runs if r not in finished and r not in kept]
    jobs, threads = jobs_and_threads(config, runs=len(pending))
    label = lambda r: f"{r.method}-seed_{r.seed}"  # noqa: E731
    say(
        f"{experiment.name}: {len(runs)} runs, {len(finished)} finished (skipped), "
        + (f"{len(kept)} partial with no checkpoint (kept), " if kept else "")
        + f"{len(pending)} to run; "
        f"{config.launcher} launcher, {jobs or 'unlimited'} job(s) x {threads} thread(s)"
    )
    for run in finished:
        say(f"  finished: {label(run)} (results in {config.results_dir}/{experiment.name}/{run.method})")
    for run in kept:
        say(
            f"  kept: {label(run)}: its results stop at {stranded[run.run_dir]:,} updates and {run.run_dir} "
            "has no checkpoint to resume them from; running it would start again from update 0 and "
            "replace them (--rerun does that)"
        )
    common = dict(
        experiment=str(experiment.path),
        threads=threads,
        runs_dir=config.runs_dir,
        datasets_dir=datasets_dir,
        results_dir=config.results_dir,
        device=config.device,
        keep_checkpoints=config.keep_checkpoints,
        cwd=os.getcwd(),
    )
    recipes = list(dict.fromkeys(r.recipe for r in pending))
    data_specs = [
        JobSpec(kind="data", recipe=name, **common)
        for name in recipes
        if not is_complete(
            resolve.recipe_dir(experiment, name, datasets_dir), resolve.recipe_fingerprint(experiment, name)
        )
    ]
    run_specs = [JobSpec(kind="run", method=r.method, seed=r.seed, **common) for r in pending]
    if config.dry_run:
        for spec in data_specs + run_specs:
            say(f"  would run: {spec.name}")
        return SweepOutcome([label(r) for r in runs], [label(r) for r in finished + kept], [])
    launcher = make_launcher(config, jobs, threads, Path(config.runs_dir) / experiment.name / "jobs")
    outcomes = launcher.run(data_specs) if data_specs else []
    if any(not o.ok for o in outcomes):
        failed = ", ".join(o.job for o in outcomes if not o.ok)
        say(f"dataset job(s) failed ({failed}); no run started")
        return SweepOutcome([label(r) for r in runs], [label(r) for r in finished + kept], outcomes)
    outcomes += launcher.run(run_specs) if run_specs else []
    if config.report:
        from hecrl_agents.experiments.report import ReportConfig, write_report

        write_report(
            ReportConfig(paths=[str(Path(config.results_dir) / experiment.name)], pages_dir=config.pages_dir)
        )
    return SweepOutcome([label(r) for r in runs], [label(r) for r in finished + kept], outcomes)
