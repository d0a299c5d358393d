"""Every kept checkpoint of a run evaluated on more tasks: does its curve move with the policy or the tasks?

A sweep's learning curve reads 20 tasks per point, so one task is 5 points and a seed's success can move by
tens of points between evaluations with little change in the policy. A run trained with
``hecrl-sweep ... --keep-checkpoints`` (``keep_checkpoints = true`` for hecrl-train) keeps
``checkpoints/step_<N>.pt`` of every evaluation; this evaluates each of them on ``--episodes`` tasks (episode
k resets with the run's eval.seed + k, so the curve's own tasks come first and every step sees the same
tasks) and writes one CSV row per step: the success on all of them, on the curve's own tasks (the
first ``eval.episodes``) and on the rest, beside the curve's reading from the run's history. A row is
appended as each step finishes, so a stopped run of this script resumes where it was.

    uv run python experiments/diagnostics/reevaluate.py runs/cpu/ppp-cube-1-state/hiql/seed_0 \
        --episodes 100 --out results/diagnostics/hiql-ppp-cube-1-seed_0-eval100.csv \
        --plot docs/results/diagnostics/hiql-ppp-cube-1-seed_0-eval100.png
    ... --steps 20000,40000        only these evaluations
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import torch

COLUMNS = [
    "step",
    "episodes",
    "success",
    "success_own",
    "success_rest",
    "success_curve",
    "success_fraction",
    "interaction_rate",
    "solved_at_reset",
    "eval_seconds",
]
STEP_FILE = re.compile(r"step_(\d+)\.pt")


def kept_checkpoints(run_dir: Path) -> dict[int, Path]:
    """{step: checkpoint} of the run's kept evaluations (checkpoints/step_<N>.pt)."""
    folder = run_dir / "checkpoints"
    found = {int(m.group(1)): p for p in folder.glob("step_*.pt") if (m := STEP_FILE.fullmatch(p.name))}
    if not found:
        raise SystemExit(
            f"{folder} has no step_<N>.pt checkpoints: train the run with keep_checkpoints = true "
            "(hecrl-sweep --keep-checkpoints) to keep one per evaluation"
        )
    return dict(sorted(found.items()))


def done_steps(path: Path) -> set[int]:
    if not path.is_file():
        return set()
    with path.open() as file:
        return {int(row["step"]) for row in csv.DictReader(file)}


def evaluate_checkpoint(path: Path, episodes: int, device: str) -> dict:
    """One CSV row: the checkpoint evaluated on ``episodes`` tasks of its own protocol (no videos)."""
    from hecrl_agents.config import config_from_dict
    from hecrl_agents.evaluate import evaluate
    from hecrl_agents.train import load_agent

    agent, saved = load_agent(path, device)
    own = config_from_dict(saved["config"]).eval
    config = dataclasses.replace(own, episodes=episodes, videos=0)
    with torch.no_grad(), tempfile.TemporaryDirectory() as folder:
        metrics = evaluate(agent, config.env_id or saved["env_id"], saved["env_kwargs"], config, Path(folder))
        episodes_run = json.loads((Path(folder) / "metrics.json").read_text())["episodes"]
    per_episode = [e["success"] for e in episodes_run]
    first = min(own.episodes, episodes)
    rest = per_episode[first:]
    curve = next((h["success"] for h in saved["history"] if h.get("step") == saved["step"]), None)
    return {
        "step": saved["step"],
        "episodes": episodes,
        "success": metrics["success"],
        "success_own": sum(per_episode[:first]) / first,
        "success_rest": sum(rest) / len(rest) if rest else "",
        "success_curve": "" if curve is None else curve,
        "success_fraction": metrics["success_fraction"],
        "interaction_rate": metrics["interaction_rate"],
        "solved_at_reset": metrics["solved_at_reset"],
        "eval_seconds": round(metrics["eval_seconds"], 1),
    }


def plot(csv_path: Path, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with csv_path.open() as file:
        rows = sorted(csv.DictReader(file), key=lambda r: int(r["step"]))
    steps = [int(r["step"]) for r in rows]
    figure, axis = plt.subplots(figsize=(6, 3.5))
    episodes = rows[-1]["episodes"]
    axis.plot(steps, [100 * float(r["success"]) for r in rows], "o-", label=f"{episodes} tasks")
    read = [r for r in rows if r["success_curve"] != ""]
    if read:
        curve = [100 * float(r["success_curve"]) for r in read]
        label = "the curve's reading (its own tasks)"
        axis.plot([int(r["step"]) for r in read], curve, "s--", alpha=0.7, label=label)
    axis.set(xlabel="updates", ylabel="success (%)", ylim=(-2, 102), title=title)
    axis.grid(alpha=0.3)
    axis.legend()
    figure.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(png, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a run directory (RUN/checkpoints/step_<N>.pt inside)")
    parser.add_argument("--episodes", type=int, default=100, help="tasks per checkpoint (default 100)")
    parser.add_argument("--out", type=Path, required=True, help="the CSV (appended to; a rerun resumes)")
    parser.add_argument("--steps", help="comma-separated steps to evaluate (default: every kept one)")
    parser.add_argument("--plot", type=Path, help="also a PNG of the re-evaluated curve beside the run's")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"--episodes {args.episodes}: evaluate at least one task")
    checkpoints = kept_checkpoints(args.run_dir)
    if args.steps:
        wanted = {int(s) for s in args.steps.split(",")}
        missing = sorted(wanted - set(checkpoints))
        if missing:
            raise SystemExit(f"no kept checkpoint at step(s) {missing}; kept: {sorted(checkpoints)}")
        checkpoints = {s: p for s, p in checkpoints.items() if s in wanted}
    done = done_steps(args.out)
    todo = {s: p for s, p in checkpoints.items() if s not in done}
    print(f"{args.run_dir}: {len(checkpoints)} kept, {len(checkpoints) - len(todo)} already in {args.out}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for index, (step, path) in enumerate(todo.items(), 1):
        started = time.perf_counter()
        row = evaluate_checkpoint(path, args.episodes, args.device)
        new = not args.out.is_file()
        with args.out.open("a", newline="") as file:
            writer = csv.DictWriter(file, COLUMNS)
            if new:
                writer.writeheader()
            writer.writerow(row)
        curve = "" if row["success_curve"] == "" else f", the curve read {100 * row['success_curve']:.0f}%"
        print(
            f"[{index}/{len(todo)}] step {step:,}: {100 * row['success']:.0f}% of {args.episodes} tasks "
            f"(own {100 * row['success_own']:.0f}%{curve}) in {time.perf_counter() - started:.0f} s",
            flush=True,
        )
    if args.plot and args.out.is_file():
        plot(args.out, args.plot, f"{args.run_dir.parent.name} {args.run_dir.name}: re-evaluated")
        print(f"wrote {args.plot}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
