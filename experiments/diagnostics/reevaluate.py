"""Every kept checkpoint of a run evaluated on more tasks: does its curve move with the policy or the tasks?

A sweep's learning curve reads 20 tasks per point, so one task is 5 points and a seed's success can move by
tens of points between evaluations with little change in the policy. A run trained with
``hecrl-sweep ... --keep-checkpoints`` (``keep_checkpoints = true`` for hecrl-train) keeps
``checkpoints/update_<N>.pt`` of every evaluation; this evaluates each of them on ``--episodes`` tasks
(episode k resets with the run's eval.seed + k, so the curve's own tasks come first and every step sees
the same tasks) and writes one CSV row per step: the success on all of them, on the curve's own tasks
(the first ``eval.episodes``) and on the rest, beside the curve's reading from the run's history. A row
is appended as each step finishes, so a stopped run of this script resumes where it was.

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
import tempfile
import time
from pathlib import Path

import torch

COLUMNS = [
    "run",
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
KEPT_FILE = re.compile(r"update_(\d+)\.pt")


def kept_checkpoints(run_dir: Path) -> dict[int, Path]:
    """{step: checkpoint} of the run's kept evaluations (checkpoints/update_<N>.pt)."""
    folder = run_dir / "checkpoints"
    if not folder.is_dir():
        raise SystemExit(f"{run_dir} is not a run directory: it has no checkpoints/ folder")
    found = {int(m.group(1)): p for p in folder.glob("update_*.pt") if (m := KEPT_FILE.fullmatch(p.name))}
    if not found:
        raise SystemExit(
            f"{folder} has no update_<N>.pt checkpoints (only latest.pt and best.pt are kept unless the run "
            "was trained with keep_checkpoints = true, hecrl-sweep --keep-checkpoints)"
        )
    return dict(sorted(found.items()))


def parse_steps(text: str) -> set[int]:
    try:
        return {int(part) for part in text.split(",")}
    except ValueError:
        raise SystemExit(
            f"--steps {text!r}: expected comma-separated update counts, e.g. 20000,40000"
        ) from None


def done_steps(path: Path, run: str, episodes: int) -> set[int]:
    """Steps already in the CSV; refuses a CSV of another run or another episode count (one file, one
    protocol)."""
    if not path.is_file() or path.stat().st_size == 0:
        return set()
    with path.open() as file:
        rows = list(csv.DictReader(file))
    for row in rows:
        if row.get("run") != run or int(row["episodes"]) != episodes:
            raise SystemExit(
                f"{path} holds rows of {row.get('run')} on {row['episodes']} tasks; this is {run} on "
                f"{episodes}: write to another --out"
            )
    return {int(row["step"]) for row in rows}


def successes(path: Path, episodes: int, device: str) -> tuple[dict, list[float], dict]:
    """(mean metrics, every episode's success in episode order, the checkpoint dict) of the checkpoint
    evaluated on ``episodes`` tasks of its own protocol, without videos."""
    from hecrl_agents.config import config_from_dict
    from hecrl_agents.evaluate import evaluate
    from hecrl_agents.train import load_agent

    agent, saved = load_agent(path, device)
    config = dataclasses.replace(config_from_dict(saved["config"]).eval, episodes=episodes, videos=0)
    env_id = config.env_id or saved["env_id"]
    with torch.no_grad(), tempfile.TemporaryDirectory() as folder:
        metrics = evaluate(
            agent, env_id, saved["env_kwargs"], config, Path(folder), encoder=saved.get("encoder")
        )
        per_episode = json.loads((Path(folder) / "metrics.json").read_text())["episodes"]
    return metrics, [e["success"] for e in sorted(per_episode, key=lambda e: e["episode"])], saved


def evaluate_checkpoint(path: Path, run: str, episodes: int, device: str) -> dict:
    """One CSV row. success_own is blank when fewer tasks than the curve's own are evaluated."""
    metrics, per_episode, saved = successes(path, episodes, device)
    own = saved["config"]["eval"]["episodes"]
    rest = per_episode[own:]
    curve = next((h["success"] for h in saved["history"] if h.get("step") == saved["step"]), None)
    return {
        "run": run,
        "step": saved["step"],
        "episodes": episodes,
        "success": metrics["success"],
        "success_own": sum(per_episode[:own]) / own if episodes >= own else "",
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
    figure, axis = plt.subplots(figsize=(6, 3.5))
    steps = [int(r["step"]) for r in rows]
    axis.plot(steps, [100 * float(r["success"]) for r in rows], "o-", label=f"{rows[0]['episodes']} tasks")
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
    parser.add_argument("run_dir", type=Path, help="a run directory (RUN/checkpoints/update_<N>.pt inside)")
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
        wanted = parse_steps(args.steps)
        missing = sorted(wanted - set(checkpoints))
        if missing:
            raise SystemExit(f"no kept checkpoint at step(s) {missing}; kept: {sorted(checkpoints)}")
        checkpoints = {s: p for s, p in checkpoints.items() if s in wanted}
    run = str(args.run_dir)
    done = done_steps(args.out, run, args.episodes)
    todo = {s: p for s, p in checkpoints.items() if s not in done}
    print(f"{run}: {len(checkpoints)} kept, {len(checkpoints) - len(todo)} already in {args.out}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for index, (step, path) in enumerate(todo.items(), 1):
        started = time.perf_counter()
        row = evaluate_checkpoint(path, run, args.episodes, args.device)
        header = not args.out.is_file() or args.out.stat().st_size == 0
        with args.out.open("a", newline="") as file:
            writer = csv.DictWriter(file, COLUMNS)
            if header:
                writer.writeheader()
            writer.writerow(row)
        own = "" if row["success_own"] == "" else f"; its own tasks {100 * row['success_own']:.0f}%"
        curve = "" if row["success_curve"] == "" else f", the curve read {100 * row['success_curve']:.0f}%"
        print(
            f"[{index}/{len(todo)}] step {step:,}: {100 * row['success']:.0f}% of {args.episodes} tasks"
            f"{own}{curve} ({time.perf_counter() - started:.0f} s)",
            flush=True,
        )
    if args.plot and args.out.is_file():
        plot(args.out, args.plot, f"{args.run_dir.parent.name} {args.run_dir.name}: re-evaluated")
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
