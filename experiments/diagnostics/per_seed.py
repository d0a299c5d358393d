"""Per-seed evaluation numbers of a sweep's results, as the docs' hand-written tables quote them.

The generated pages average over seeds; a diagnosis compares single runs at the same updates. This
prints, for each METHOD/SEED, one row per evaluation with the chosen keys of its result file.

    uv run python experiments/diagnostics/per_seed.py results/cpu/ppp-cube-1-state \
        gciql/2 ec-iql/2 ec-iql-mlp-actor/2 ec-iql-mlp-values/2
    ... --keys success,probe_value_rank_far,interaction_rate
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_KEYS = "success,probe_value_rank_far,interaction_rate"


def rows(results_dir: Path, run: str, keys: list[str]) -> list[list[str]]:
    """Rows [run, updates, key values...] of one METHOD/SEED result file."""
    method, _, seed = run.partition("/")
    path = results_dir / method / f"seed_{seed}.json"
    if not seed.isdigit() or not path.is_file():
        raise SystemExit(f"{run!r}: expected METHOD/SEED with a result file at {path}")
    result = json.loads(path.read_text())
    out = []
    for evaluation in result["evaluations"]:
        cells = []
        for key in keys:
            value = evaluation.get(key)
            cells.append(
                "-" if value is None else f"{100 * value:.0f}" if key == "success" else f"{value:.2f}"
            )
        out.append([run, f"{int(evaluation['step']):,}", *cells])
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results_dir", type=Path, help="an experiment's results folder")
    parser.add_argument("runs", nargs="+", help="METHOD/SEED, e.g. gciql/2")
    parser.add_argument("--keys", default=DEFAULT_KEYS, help=f"evaluation keys (default {DEFAULT_KEYS})")
    args = parser.parse_args(argv)
    keys = args.keys.split(",")
    header = ["run", "updates", *(("success (%)" if k == "success" else k) for k in keys)]
    table = [header, ["---"] * len(header)]
    for run in args.runs:
        table += rows(args.results_dir, run, keys)
    sys.stdout.write("".join("| " + " | ".join(r) + " |\n" for r in table))


if __name__ == "__main__":
    main()
