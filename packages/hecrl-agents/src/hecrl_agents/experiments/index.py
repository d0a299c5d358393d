"""``docs/results.md``: every published experiment's measured rows beside the paper's, with budgets.

The file is generated, except for its notes: text between ``<!-- notes:KEY -->`` and
``<!-- /notes:KEY -->`` is hand-written and kept as it is when the file is made again (``summary`` at
the top for the verdicts, one block per experiment for what its numbers mean).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from hecrl_agents.experiments.pages import (
    BUDGET_HEADER,
    BUDGET_NOTE,
    METRIC_NAMES,
    budget_row,
    common_budget_text,
    md_table,
    page_paths,
    paper_cell,
)
from hecrl_agents.experiments.paper import PaperResults
from hecrl_agents.experiments.stats import updates_to_threshold
from hecrl_agents.experiments.summary import ExperimentSummary

NOTES = re.compile(r"<!-- notes:(?P<key>\S+) -->\n(?P<body>.*?)<!-- /notes:(?P=key) -->", re.S)
EMPTY_NOTE = "_No notes yet. Write here; `hecrl-report` keeps the text between these markers._\n"


def read_notes(path: Path) -> dict[str, str]:
    """The hand-written blocks of an existing file, by key."""
    if not path.is_file():
        return {}
    return {m["key"]: m["body"] for m in NOTES.finditer(path.read_text())}


def notes_block(key: str, notes: dict[str, str]) -> str:
    return f"<!-- notes:{key} -->\n{notes.get(key, EMPTY_NOTE)}<!-- /notes:{key} -->\n"


def write_index(
    summaries: list[ExperimentSummary],
    paper: PaperResults,
    path: str | Path,
    pages_dir: str | Path,
    threshold: float,
) -> Path:
    path = Path(path)
    notes = read_notes(path)
    published = [s for s in summaries if s.publish]
    parts = [
        "# Results\n",
        "Measured rows beside the paper's numbers. Generated from `results/` by "
        f"`hecrl-report results --index {path.as_posix()}`; only the notes blocks are hand-written (the "
        "generator keeps them). Experiments are files under `experiments/`; run one with "
        "`hecrl-sweep experiments/NAME.toml`. Success is in percent, mean ± std over seeds "
        "[stratified-bootstrap 95% interval]; the paper reports mean ± std over 4 seeds at 1-3M updates.\n",
        notes_block("summary", notes),
        _budget_table(published),
    ]
    for summary in published:
        page, _ = page_paths(Path(pages_dir), summary.name)
        parts.append(_experiment_section(summary, paper, os.path.relpath(page, path.parent), threshold))
        parts.append(notes_block(summary.name, notes))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts).rstrip() + "\n")
    return path


def _budget_table(summaries: list[ExperimentSummary]) -> str:
    rows = [[summary.name, *budget_row(method)] for summary in summaries for method in summary.methods]
    if not rows:
        return "## Budgets\n\nNo results yet.\n"
    return f"## Budgets\n\nEvery row's budget. {BUDGET_NOTE}\n\n" + md_table(
        ["experiment", *BUDGET_HEADER], rows
    )


def _experiment_section(summary: ExperimentSummary, paper: PaperResults, page: str, threshold: float) -> str:
    metric = summary.metric
    name = METRIC_NAMES.get(metric, metric)
    rows = []
    for method in summary.methods:
        aggregate = method.final(metric)
        ours = f"{aggregate.text()} ({aggregate.seeds()})" if aggregate else "-"
        reset = method.final("solved_at_reset")
        if reset is not None:
            ours += f"; solved at reset {reset.mean:.0f}%"
        curves = method.curves(metric)
        crossing = "-"
        if curves and len(curves[0]) > 1:
            crossing = updates_to_threshold(
                [{s: v / 100 for s, v in c.items()} for c in curves], threshold
            ).text()
        b = method.budget()
        step = method.common_step()
        updates = f"{b['updates']:,} updates" if step is None else common_budget_text(step, b)
        budget = f"{updates}, {b['transitions']:,} transitions, {b['eval_episodes']} episodes"
        rows.append([method.label, ours, paper_cell(paper, summary, method)[0], crossing, budget])
    header = ["method", f"ours: {name}", "paper", f"updates to {threshold:.0%}", "budget"]
    text = f"## {summary.title}\n\n`{summary.name}`, row {summary.row}: "
    text += f"[the page with curves and videos]({page}).\n\n"
    if summary.experiment is not None and summary.experiment.notes:
        text += summary.experiment.notes.strip() + "\n\n"
    return text + md_table(header, rows)
