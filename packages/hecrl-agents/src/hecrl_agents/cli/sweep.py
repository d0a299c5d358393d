"""``hecrl-sweep EXPERIMENT [--seeds 0,1,2] [--launcher local|slurm|ray] [--jobs N]``.

Collects the experiment's datasets once, then trains and evaluates every (method, seed) whose results
are not already in results/ (an interrupted run resumes). ``--print-config`` prints every run's resolved
TrainConfig without running; ``--help`` lists every flag.
"""

from __future__ import annotations

import signal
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


def _stop(signum, frame) -> None:
    """SIGTERM of the sweep (``kill PID``, a cluster's time limit) stops it as Ctrl-C does: its local jobs
    are stopped too (each saves its checkpoint), none is left running."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: list[str] | None = None) -> None:
    command = positional(SweepConfig, ["experiment"], ["EXPERIMENT"])
    config = parse(command, argv, prog="hecrl-sweep", description=__doc__, show=_show)
    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        outcome = run_sweep(config)
    except ERRORS as error:
        fail(error)
    except KeyboardInterrupt as stop:  # the launcher stopped its running jobs, each saving its checkpoint
        print(f"stopped ({stop or 'Ctrl-C'}): the same command resumes every unfinished run", file=sys.stderr)
        sys.exit(130)
    finally:
        signal.signal(signal.SIGTERM, previous)
    if outcome.failed:
        for failure in outcome.failed:
            if failure.stopped:
                print(f"stopped: job {failure.job}: {failure.error}", file=sys.stderr)
            else:
                print(f"error: job {failure.job} failed: {failure.error}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
