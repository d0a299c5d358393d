"""``hecrl-report``: result files -> one page per experiment (and, on request, docs/results.md)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hecrl_agents.experiments.index import write_index
from hecrl_agents.experiments.pages import write_page
from hecrl_agents.experiments.paper import PaperResults, find_paper_csv
from hecrl_agents.experiments.results import find_results, read_result
from hecrl_agents.experiments.summary import group_results


@dataclass
class ReportConfig:
    """Tables, plots and pages from sweep results."""

    paths: list[str]
    """Results folders (results/ or results/<experiment>), result JSONs, or run directories."""
    pages_dir: str = "docs/results"
    """One page per experiment: <pages_dir>/<experiment>.md, figures and CSVs beside it."""
    index: str | None = None
    """Also write this overview (docs/results.md) from the same results; pass the whole results/."""
    paper_csv: str | None = None
    """The paper's numbers; default: experiments/paper/results.csv under the current folder."""
    experiments_dir: str = "experiments"
    """Where experiment files are looked up (titles, method order, notes)."""
    threshold: float = 0.5
    """Success level of the updates-to-threshold column."""


def load_paper(config: ReportConfig) -> PaperResults:
    csv = Path(config.paper_csv) if config.paper_csv else find_paper_csv(Path.cwd())
    if csv is None:
        print("note: no experiments/paper/results.csv found; the paper's columns stay empty", flush=True)
        return PaperResults.empty()
    if not csv.is_file():
        raise FileNotFoundError(f"--paper-csv {csv} does not exist")
    return PaperResults.read(csv)


def write_report(config: ReportConfig) -> list[Path]:
    """Write the pages (and the index); returns the files written."""
    if not 0.0 < config.threshold <= 1.0:
        raise ValueError(f"--threshold {config.threshold}: expected a success level in (0, 1]")
    paths = find_results(config.paths)
    if not paths and not config.index:
        raise FileNotFoundError(f"no result files in {', '.join(config.paths)} (run hecrl-sweep first)")
    summaries = group_results([read_result(p) for p in paths], config.experiments_dir)
    paper = load_paper(config)
    written = [write_page(s, paper, config.pages_dir, config.threshold) for s in summaries]
    if config.index:
        written.append(write_index(summaries, paper, config.index, config.pages_dir, config.threshold))
    return written
