"""The paper's reported numbers (``experiments/paper/results.csv``, a copy of its tables' values).

Columns: ``table`` (main, ablation, factoredness, generalisation), ``row`` (e.g. "PPP-Cube-3 (state)"),
``method`` (the paper's name), ``mean``, ``std`` (over the paper's 4 seeds) and ``metric``.
Success and coverage are percentages; factoredness is modified cubes per subgoal.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

PAPER_TABLES = ("main", "ablation", "factoredness", "generalisation")
PAPER_CSV = Path("experiments") / "paper" / "results.csv"


@dataclass(frozen=True)
class PaperNumber:
    """One cell of the paper's tables."""

    mean: float
    std: float
    metric: str

    def text(self, digits: int = 1) -> str:
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


class PaperResults:
    """Lookup of (table, row, method) -> PaperNumber."""

    def __init__(self, numbers: dict[tuple[str, str, str], PaperNumber], source: Path | None = None):
        self.numbers = numbers
        self.source = source

    @classmethod
    def read(cls, path: str | Path) -> PaperResults:
        path = Path(path)
        numbers = {}
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            expected = {"table", "row", "method", "mean", "std", "metric"}
            if set(reader.fieldnames or ()) != expected:
                raise ValueError(f"{path}: columns {reader.fieldnames}; expected {sorted(expected)}")
            for line in reader:
                key = (line["table"], line["row"], line["method"])
                numbers[key] = PaperNumber(float(line["mean"]), float(line["std"]), line["metric"])
        return cls(numbers, path)

    @classmethod
    def empty(cls) -> PaperResults:
        return cls({})

    def get(self, table: str, row: str | None, method: str) -> PaperNumber | None:
        return self.numbers.get((table, row or "", method))


def find_paper_csv(start: str | Path) -> Path | None:
    """``experiments/paper/results.csv`` of the tree ``start`` lies in (a file or folder), if any."""
    start = Path(start).resolve()
    for folder in [start, *start.parents]:
        if folder.name == "experiments" and (folder / "paper" / "results.csv").is_file():
            return folder / "paper" / "results.csv"
        if (folder / PAPER_CSV).is_file():
            return folder / PAPER_CSV
    return None
