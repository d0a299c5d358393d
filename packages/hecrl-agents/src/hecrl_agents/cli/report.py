"""``hecrl-report RESULTS...``: tables (Markdown, CSV), plots and one page per experiment.

hecrl-report results/cpu/ppp-cube-1-state          # docs/results/cpu/ppp-cube-1-state.md
hecrl-report results --index docs/results.md       # every page and the overview with the paper
"""

from __future__ import annotations

import dataclasses
import json
import sys

import tyro

from hecrl_agents.cli.config_file import expand_config_file
from hecrl_agents.experiments.report import ReportConfig, write_report


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    config = tyro.cli(ReportConfig, args=expand_config_file(argv), description=__doc__)
    if config.print_config:
        print(json.dumps(dataclasses.asdict(config), indent=2))
        return
    try:
        written = write_report(config)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    for path in written:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
