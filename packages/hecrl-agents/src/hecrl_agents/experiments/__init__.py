"""Experiments as files, sweeps over them, and the reports made from their results.

- ``schema`` / ``resolve``: experiment TOML files -> checked dataclasses -> a TrainConfig per run
- ``datasets``: a recipe's data, made once under a lock (collection, encoder, encoding)
- ``jobs`` / ``launchers`` / ``sweep``: one job per (method, seed) on local processes, SLURM or Ray
- ``results``: the per-run metrics JSON and curve CSV under results/
- ``stats`` / ``summary`` / ``plots`` / ``pages`` / ``index`` / ``report``: tables, figures and pages

Commands: ``hecrl-sweep`` and ``hecrl-report`` (``hecrl_agents.cli``).
"""

from hecrl_agents.experiments.resolve import load_experiment, plan_runs, train_config
from hecrl_agents.experiments.schema import Experiment, ExperimentError

__all__ = ["Experiment", "ExperimentError", "load_experiment", "plan_runs", "train_config"]
