"""Diagnosis (issue 17): does EC-IQL's policy exploit its EIT critic? Every policy judged by every critic.

In IQL the actor climbs Q1 (DDPG+BC), so a critic that over-values actions away from the data's gives
a policy that gains on its own critic and not in the env. Row a's probes point that way: the policies
trained on an EIT twin Q gain more on it over the data's action (``probe_q_policy_minus_data`` about
1.3-1.45 at 10,000-20,000 updates) than those trained on an MLP Q (1.0-1.2), and solve fewer tasks.
A critic's own verdict cannot separate "a better action" from "an over-valued one"; a second critic,
trained on the same data but not climbed by this policy, can. This script loads finished runs'
checkpoints, takes held-out (s, a, g) pairs of the dataset's validation episodes (the training
probes' pairs) and, for every policy P and every critic C, prints

    gain(P, C) = mean over pairs of  Qc(s, pi_P(s, g), g) - Qc(s, a_data, g)

with Qc = min of C's twin critics (the value's target, so no single head's optimism), in steps of the
-1-per-step return. The diagonal is the policy judged by its own critic; a policy whose gain is large on
the diagonal and small in the other columns has found its critic's errors rather than better actions.
It also prints, per run, the twin critics' disagreement |Q1 - Q2| at the policy's action and at the
data's: an actor that climbs Q1 where Q2 does not follow is outside what the data pins down.

    uv run python experiments/diagnostics/critic_judges.py --dataset runs/datasets/ppp1-fb0e8e6b4254 \
        --runs runs/cpu/ppp-cube-1-state --methods ec-iql/2 ec-iql-mlp-q/1 ec-iql-mlp-values/1 \
        --out results/diagnostics/critic-judges-ppp-cube-1.csv

Reads ``checkpoints/latest.pt`` of each METHOD/SEED (the update it holds is printed); no env steps.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import torch

from hecrl_agents.diagnostics import probe_pairs
from hecrl_agents.train import load_agent
from hecrl_data.dataset import Dataset


def q_values(agent, pairs, actions: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Both of ``agent``'s critics at (s, actions, g) for every pair, shape (2, N)."""
    out = []
    for start in range(0, len(actions), chunk):
        rows = slice(start, start + chunk)
        s, g = agent.prepare(pairs.observations[rows]), agent.prepare(pairs.goals[rows])
        a = torch.as_tensor(actions[rows], dtype=torch.float32, device=s.device)
        with torch.no_grad(), agent.autocast():
            out.append(agent.critic(s, a, g).float().cpu())
    return torch.cat(out, dim=1).numpy().astype(np.float64)


def policy_actions(agent, pairs, chunk: int = 1024) -> np.ndarray:
    """The actor's (deterministic) action at every pair's (s, g)."""
    out = []
    for start in range(0, len(pairs.actions), chunk):
        rows = slice(start, start + chunk)
        s, g = agent.prepare(pairs.observations[rows]), agent.prepare(pairs.goals[rows])
        with torch.no_grad(), agent.autocast():
            out.append(agent.actor(s, g).float().cpu())
    return torch.cat(out).numpy().astype(np.float64)


def load_runs(runs_dir: Path, names: list[str]) -> dict[str, tuple[object, int]]:
    """METHOD/SEED -> (agent, the update its latest checkpoint holds)."""
    agents = {}
    for name in names:
        method, _, seed = name.partition("/")
        path = runs_dir / method / f"seed_{seed}" / "checkpoints" / "latest.pt"
        if not seed.isdigit() or not path.is_file():
            raise SystemExit(f"{name!r}: expected METHOD/SEED with a checkpoint at {path}")
        agent, checkpoint = load_agent(path)
        if getattr(agent, "hierarchical", False) or not hasattr(agent, "critic"):
            raise SystemExit(f"{name!r}: not a flat IQL-family agent with a twin critic")
        agents[name] = (agent, int(checkpoint.get("step", -1)))
    return agents


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="the dataset the runs trained on")
    parser.add_argument("--runs", type=Path, required=True, help="an experiment's runs folder")
    parser.add_argument("--methods", nargs="+", required=True, help="METHOD/SEED, e.g. ec-iql/2")
    parser.add_argument("--pairs-per-episode", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0, help="seed of the held-out pairs")
    parser.add_argument("--out", type=Path, help="CSV of every (policy, critic) gain")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    dataset = Dataset(args.dataset)
    pairs = probe_pairs(dataset, "val", args.pairs_per_episode, seed=args.seed)
    runs = load_runs(args.runs, args.methods)
    names = list(runs)
    data_q = {c: q_values(runs[c][0], pairs, pairs.actions) for c in names}
    rows = []
    for p in names:
        pi = policy_actions(runs[p][0], pairs)
        distance = float(np.sqrt(((pi - pairs.actions) ** 2).sum(-1)).mean())
        for c in names:
            q_pi = q_values(runs[c][0], pairs, pi)
            gain = q_pi.min(0) - data_q[c].min(0)
            rows.append(
                {
                    "policy": p,
                    "policy_update": runs[p][1],
                    "critic": c,
                    "critic_update": runs[c][1],
                    "gain_min_q": float(gain.mean()),
                    "gain_q1": float((q_pi[0] - data_q[c][0]).mean()),
                    "twin_gap_policy": float(np.abs(q_pi[0] - q_pi[1]).mean()),
                    "twin_gap_data": float(np.abs(data_q[c][0] - data_q[c][1]).mean()),
                    "action_distance": distance,
                    "pairs": len(pairs.actions),
                }
            )

    width = max(len(n) for n in names)
    print(f"{len(pairs.actions)} held-out pairs; gain of each policy's action over the data's, min of twin Q")
    print(" " * (width + 2) + "  ".join(f"{c:>{width}}" for c in names) + "   |pi - a|")
    for p in names:
        cells = [f"{r['gain_min_q']:>{width}.2f}" for r in rows if r["policy"] == p]
        distance = next(r["action_distance"] for r in rows if r["policy"] == p)
        print(f"{p:<{width}}  " + "  ".join(cells) + f"   {distance:.2f}")
    print("\ntwin-critic disagreement |Q1 - Q2| of each run's critic at its own policy's action / the data's")
    for r in rows:
        if r["policy"] == r["critic"]:
            print(f"{r['policy']:<{width}}  {r['twin_gap_policy']:.2f} / {r['twin_gap_data']:.2f}")
    print("\nupdates: " + ", ".join(f"{n} {runs[n][1]:,}" for n in names))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with args.out.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
