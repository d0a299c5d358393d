"""``hecrl-sweep EXPERIMENT [--seeds 0,1,2] [--launcher local|slurm|ray] [--jobs N]``.

Collects the experiment's datasets once, then trains and evaluates every (method, seed) whose results
are not already in results/ (an interrupted run resumes). ``--print-config`` prints every run's resolved
TrainConfig without running; ``--help`` lists every flag.
"""

from __future__ import annotations

import sys

from hecrl_agents.cli.common import fail
from hecrl_agents.config import ConfigError
from hecrl_agents.experiments.schema import ExperimentError
from hecrl_agents.experiments.sweep import SweepConfig, describe_sweep, run_sweep
from hecrl_data.cli.command import parse, positional

ERRORS = (ExperimentError, ConfigError, FileNotFoundError, RuntimeError)


def _show(config: SweepConfig) -> dict:
    try:
        return describe_sweep(config)
    except ERRORS as error:
        fail(error)


def main(argv: list[str] | None = None) -> None:
    command = positional(SweepConfig, ["experiment"], ["EXPERIMENT"])
    config = parse(command, argv, prog="hecrl-sweep", description=__doc__, show=_show)
    try:
        outcome = run_sweep(config)
    except ERRORS as error:
        fail(error)
    if outcome.failed:
        for failure in outcome.failed:
            if failure.stopped:
                print(f"stopped: job {failure.job}: {failure.error}", file=sys.stderr)
            else:
                print(f"error: job {failure.job} failed: {failure.error}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
