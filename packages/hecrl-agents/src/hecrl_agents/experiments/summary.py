"""Result files grouped into experiments and methods, with the numbers the report prints.

``group_results`` reads result JSONs (``results.py``), keeps the newest per (experiment, method, seed),
and orders methods as the experiment file lists them when that file is found. Success and coverage
are shown in percent, as the paper does; factoredness in modified cubes per subgoal.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from hecrl_agents.experiments.schema import Experiment, ExperimentError, read_experiment
from hecrl_agents.experiments.stats import Aggregate

PERCENT_METRICS = ("success", "final_coverage", "success_fraction", "solved_at_reset")


def env_row(env_id: str, modality: str) -> str:
    """``PPP-Cube-1 (state)`` for ``HECRL/PPP-Cube-1-v0``."""
    name = re.sub(r"-v\d+$", "", env_id.split(":")[-1].split("/")[-1])
    return f"{name} ({modality})"


def paper_updates(preset: str | None) -> int | None:
    """The paper's update budget of a preset (its ``steps``); None for smoke presets and no preset."""
    from hecrl_agents.config import PRESETS

    if not preset or preset.startswith("smoke/") or preset not in PRESETS:
        return None
    return PRESETS[preset].get("steps")


def minutes(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    return f"{seconds / 60:.1f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def machine_text(machine: dict) -> str:
    text = f"{machine.get('nproc')} cores, {machine.get('cpu')}, torch {machine.get('torch')}"
    text += f", {machine.get('torch_threads')} threads"
    if "native_bfloat16" in machine:  # the CPU's bfloat16: the speed of precision="auto" depends on it
        text += ", native bfloat16" if machine["native_bfloat16"] else ", no native bfloat16"
    return text + (f", {machine['gpu']}" if machine.get("gpu") else "")


@dataclass
class MethodSummary:
    """Every seed of one method of one experiment."""

    name: str
    label: str
    variant: str | None
    paper: dict
    results: list[dict] = field(default_factory=list)
    figures: tuple[str, ...] = ("main",)
    """The learning-curve figures that draw it (the experiment file's ``figures``)."""

    @property
    def seeds(self) -> list[int]:
        return [r["seed"] for r in self.results]

    @property
    def unfinished(self) -> list[dict]:
        """Results of runs stopped before their last update (``done: false``; the sweep resumes them)."""
        return [r for r in self.results if not r.get("done", True)]

    def progress_text(self) -> str:
        """'seed 0 at 7,500 of 40,000 updates; ...' for the unfinished runs, '' when all are done."""
        return "; ".join(
            f"seed {r['seed']} at {r['budget']['updates']:,} of {r['budget'].get('target_updates', 0):,}"
            " updates"
            for r in self.unfinished
        )

    def common_step(self) -> int | None:
        """Where seeds stopped at different updates (runs in progress), the last evaluation all of them
        reached: their headline numbers are taken there, so that one budget is compared. None when every
        seed ends at the same evaluation (the headline is each seed's final one)."""
        steps = [[int(e["step"]) for e in r.get("evaluations", [])] for r in self.results]
        if len(steps) < 2 or not all(steps) or len({s[-1] for s in steps}) == 1:
            return None
        shared = set(steps[0]).intersection(*steps[1:])
        return max(shared) if shared else None

    def final_values(self, metric: str) -> list[float]:
        step = self.common_step()
        if step is None:
            return [float(r["final"][metric]) for r in self.results if metric in r.get("final", {})]
        return [
            float(e[metric])
            for r in self.results
            for e in r["evaluations"]
            if int(e["step"]) == step and metric in e
        ]

    def final(self, metric: str) -> Aggregate | None:
        values = self.final_values(metric)
        if not values:
            return None
        aggregate = Aggregate.of(values)
        return aggregate.scaled(100.0) if metric in PERCENT_METRICS else aggregate

    def curves(self, metric: str) -> list[dict[int, float]]:
        return [curve for _, curve in self.seed_curves(metric)]

    def seed_curves(self, metric: str) -> list[tuple[dict, dict[int, float]]]:
        """(result, {updates: value}) per seed that has the metric; percent metrics in percent."""
        scale = 100.0 if metric in PERCENT_METRICS else 1.0
        return [
            (r, {int(e["step"]): float(e[metric]) * scale for e in r["evaluations"] if metric in e})
            for r in self.results
            if any(metric in e for e in r["evaluations"])
        ]

    def factoredness(self) -> Aggregate | None:
        values = [r["factoredness"]["modified_entities"] for r in self.results if "factoredness" in r]
        return Aggregate.of(values) if values else None

    def histogram(self) -> list[int]:
        """Counts of subgoals modifying 0, 1, 2, ... cubes, summed over seeds."""
        total: list[int] = []
        for r in self.results:
            for k, count in enumerate(r.get("factoredness", {}).get("histogram", [])):
                total += [0] * (k + 1 - len(total))
                total[k] += count
        return total

    def generalisation(self, metric: str) -> dict[int, Aggregate]:
        per_count: dict[int, list[float]] = {}
        for r in self.results:
            for row in r.get("generalisation", []):
                if metric in row:
                    per_count.setdefault(int(row["objects"]), []).append(float(row[metric]))
        scale = 100.0 if metric in PERCENT_METRICS else 1.0
        return {n: Aggregate.of(v).scaled(scale) for n, v in sorted(per_count.items())}

    def generalisation_rows(self) -> dict[int, str]:
        """Object count -> the paper's generalisation row, as the results recorded them."""
        rows = {}
        for r in self.results:
            for row in r.get("generalisation", []):
                if row.get("paper_row"):
                    rows[int(row["objects"])] = row["paper_row"]
        return rows

    def training(self, tag: str) -> list[dict[int, float]]:
        """One {updates: value} per seed of a logged training scalar (e.g. actor/bc_mse)."""
        return [
            {int(s): v for s, v in r["training"][tag]} for r in self.results if tag in r.get("training", {})
        ]

    def budget(self) -> dict:
        budgets = [r["budget"] for r in self.results]
        walls = [b["wall_seconds"] for b in budgets if b.get("wall_seconds") is not None]
        extra = [b.get("variant_eval_seconds") or 0.0 for b in budgets]
        machines = list(dict.fromkeys(machine_text(r["machine"]) for r in self.results))
        training = [
            b["updates"] / (b["wall_seconds"] - (b.get("eval_seconds") or 0.0))
            for b in budgets
            if b.get("wall_seconds") and b["wall_seconds"] > (b.get("eval_seconds") or 0.0)
        ]
        rate = sum(training) / len(training) if training and not self.variant else None
        paper = paper_updates(self.results[0].get("config", {}).get("preset"))
        return {
            "seeds": len(self.results),
            "transitions": max(b["transitions"] for b in budgets),
            "updates": max(b["updates"] for b in budgets),
            "eval_episodes": max(b["eval_episodes"] for b in budgets),
            "eval_every": max(b["eval_every"] for b in budgets),
            "wall_seconds": (sum(walls) + sum(extra)) / len(walls) if walls else None,
            "machines": machines,
            "variant_of": self.results[0].get("trained_method") if self.variant else None,
            "updates_per_second": rate,
            "paper_updates": paper,
            "paper_seconds": paper / rate if paper and rate else None,
        }

    def videos(self) -> list[tuple[int, Path]]:
        """(seed, path) of the rollout videos that exist on this machine."""
        out = []
        for r in self.results:
            run_dir = Path(r.get("run_dir", ""))
            for video in r.get("videos", []):
                if (run_dir / video).is_file():
                    out.append((r["seed"], run_dir / video))
        return out


@dataclass
class ExperimentSummary:
    """The results of one experiment, with its file when it was found."""

    name: str
    title: str
    env_id: str
    modality: str
    metric: str
    paper_row: str | None
    methods: list[MethodSummary]
    experiment: Experiment | None = None

    @property
    def file(self) -> str:
        return str(self.experiment.path) if self.experiment else f"experiments/{self.name}.toml"

    @property
    def row(self) -> str:
        return self.paper_row or env_row(self.env_id, self.modality)

    @property
    def publish(self) -> bool:
        return self.experiment.publish if self.experiment else True

    def metric_keys(self) -> list[str]:
        keys = [self.metric]
        for extra in ("success_fraction", "solved_at_reset"):
            if extra != self.metric and any(m.final_values(extra) for m in self.methods):
                keys.append(extra)
        return keys


def group_results(
    results: list[dict], experiments_dir: str | Path | None = "experiments"
) -> list[ExperimentSummary]:
    """Results grouped by experiment, newest result per (experiment, method, seed)."""
    newest: dict[tuple, dict] = {}
    for result in results:
        key = (result["experiment"], result["method"], result["seed"])
        if key not in newest or result.get("created", "") >= newest[key].get("created", ""):
            newest[key] = result
    by_experiment: dict[str, list[dict]] = {}
    for result in newest.values():
        by_experiment.setdefault(result["experiment"], []).append(result)
    summaries = []
    for name in sorted(by_experiment):
        items = sorted(by_experiment[name], key=lambda r: r["seed"])
        experiment = _find_experiment(name, experiments_dir) or _find_experiment_file(
            items[0].get("experiment_file")
        )
        order = list(experiment.methods) if experiment else items[0].get("method_order", [])
        methods: dict[str, MethodSummary] = {}
        for r in items:
            if r["method"] not in methods:
                spec = experiment.methods.get(r["method"]) if experiment else None
                methods[r["method"]] = MethodSummary(
                    r["method"],
                    r["label"],
                    r.get("variant"),
                    r.get("paper", {}),
                    figures=tuple(spec.figures) if spec else ("main",),
                )
            methods[r["method"]].results.append(r)
        ranked = sorted(
            methods.values(), key=lambda m: order.index(m.name) if m.name in order else len(order)
        )
        first = items[0]
        summaries.append(
            ExperimentSummary(
                name=name,
                title=experiment.title if experiment else first.get("title", name),
                env_id=first["env_id"],
                modality=first["modality"],
                metric=first.get("metric", "success"),
                paper_row=first.get("paper_row"),
                methods=ranked,
                experiment=experiment,
            )
        )
    return summaries


def _find_experiment_file(path: str | None) -> Experiment | None:
    """The experiment file a result recorded, if it is still where it was."""
    if not path or not Path(path).is_file():
        return None
    return _read(Path(path))


def _find_experiment(name: str, experiments_dir: str | Path | None) -> Experiment | None:
    if experiments_dir is None:
        return None
    path = Path(experiments_dir) / f"{name}.toml"
    return _read(path) if path.is_file() else None


def _read(path: Path) -> Experiment | None:
    if not path.is_file():
        return None
    try:
        return read_experiment(path)
    except ExperimentError as error:
        print(f"warning: {path} does not load ({error}); reporting from the results alone", flush=True)
        return None
