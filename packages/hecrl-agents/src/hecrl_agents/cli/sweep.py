"""``hecrl-sweep EXPERIMENT [--seeds 0,1,2] [--launcher local|slurm|ray] [--jobs N]``.

Collects the experiment's datasets once, then trains and evaluates every (method, seed) whose results
are not already in results/ (an interrupted run resumes). ``--help`` lists every flag.
"""

from __future__ import annotations

import dataclasses
import json
import sys

import tyro

from hecrl_agents.cli.config_file import expand_config_file
from hecrl_agents.config import ConfigError
from hecrl_agents.experiments.schema import ExperimentError
from hecrl_agents.experiments.sweep import SweepConfig, run_sweep


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    config = tyro.cli(SweepConfig, args=expand_config_file(argv), description=__doc__)
    if config.print_config:
        print(json.dumps({"sweep": dataclasses.asdict(config)}, indent=2))
    try:
        outcome = run_sweep(config)
    except (ExperimentError, ConfigError, FileNotFoundError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    if outcome.failed:
        for failure in outcome.failed:
            print(f"error: job {failure.job} failed: {failure.error}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
