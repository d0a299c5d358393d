"""``hecrl-report RESULTS...``: tables (Markdown, CSV), plots and one page per experiment.

``hecrl-report results/cpu/ppp-cube-1-state`` writes docs/results/cpu/ppp-cube-1-state.md;

``hecrl-report results --index docs/results.md`` writes every page and the overview with the paper.
"""

from __future__ import annotations

from hecrl_agents.cli.common import fail
from hecrl_agents.experiments.report import ReportConfig, write_report
from hecrl_data.cli.command import parse, positional


def main(argv: list[str] | None = None) -> None:
    command = positional(ReportConfig, ["paths"], ["RESULTS"])
    config = parse(command, argv, prog="hecrl-report", description=__doc__)
    try:
        written = write_report(config)
    except (FileNotFoundError, ValueError) as error:
        fail(error)
    for path in written:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
