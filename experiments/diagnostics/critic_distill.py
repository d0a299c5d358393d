"""Diagnosis (issue 17): can an entity-centric critic learn *which action is better* as fast as an MLP?

Row a's EC-IQL learns when its EIT twin Q is swapped for GCIQL's MLP twin Q, and every policy judged
by every critic (``critic_judges.py``) shows the EIT critics' preferences between actions agreeing less
with the env than the MLP critics'. Inside IQL a critic's targets move with V, so this script takes the
bootstrapping away: it distils one fixed critic that is known to guide a working policy (the teacher:
the MLP twin Q of row a's ``ec-iql-mlp-q`` seed 1, 45% at 20,000 updates) into fresh critics of each
design (the students), by regression on the teacher's min(Q1, Q2)(s, a, g) at the actions an actor
meets: the data's, the teacher policy's, the data's plus Gaussian noise (std 0.3) and uniform ones, a
quarter each, on (s_i, g = s_j) pairs of the training episodes. Every ``--every`` updates it scores
the student's Q1 on held-out pairs (the probes' pairs, 8 actions each) by

- ``action_corr``: correlation, over pairs and actions, of the student's and the teacher's Q with each
  pair's mean over its 8 actions taken out: do they agree on which action is better in a state;
- ``grad_cos``: mean cosine between the student's and the teacher's dQ/da at the teacher policy's
  action: is the actor pushed the same way (the DDPG+BC actor climbs dQ1/da);
- ``mse``: mean squared error to the teacher (mostly the value of the state, not the action).

A student design that reaches the MLP student's ``action_corr`` and ``grad_cos`` in as many updates can
represent and learn the teacher's action preferences; one that lags is slow at exactly what the actor
needs from its critic, whatever its value rank.

    uv run python experiments/diagnostics/critic_distill.py --dataset runs/datasets/ppp1-fb0e8e6b4254 \
        --teacher runs/cpu/ppp-cube-1-state/ec-iql-mlp-q/seed_1 --students reference,token,mlp \
        --updates 2000 --seed 0 --out results/diagnostics/critic-distill-ppp-cube-1.csv

Rows of other (student, seed) runs in ``--out`` are kept, so give each teacher its own ``--out``;
``--plot`` draws the two scores.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
import torch
from critic_judges import policy_actions as judged_policy_actions  # this folder's script
from tqdm import tqdm

from hecrl_agents.config import build_config
from hecrl_agents.diagnostics import ProbePairs, probe_pairs
from hecrl_agents.train import build_agent, load_agent
from hecrl_data.dataset import Dataset

STUDENTS = {
    "reference": ("ppp-cube-state/ec-iql", []),
    "open": ("ppp-cube-state/ec-iql", ["eit.critic_init=open"]),
    "token": ("ppp-cube-state/ec-iql", ["eit.critic_action=token"]),
    "head": ("ppp-cube-state/ec-iql", ["eit.critic_action=head"]),
    "mlp": ("ppp-cube-state/gciql", []),
}
FIELDS = ["student", "seed", "update", "action_corr", "grad_cos", "mse", "train_mse", "seconds"]
NOISE_STD = 0.3
EVAL_ACTIONS = 8


def teacher_q(teacher, s_obs: np.ndarray, a: torch.Tensor, g_obs: np.ndarray) -> torch.Tensor:
    """min(Q1, Q2) of the teacher; differentiable in ``a``."""
    s, g = teacher.prepare(s_obs), teacher.prepare(g_obs)
    return teacher.critic(s, a, g).min(dim=0).values


def policy_actions(agent, pairs: ProbePairs) -> torch.Tensor:
    """The actor's action at every pair's (s, g), as a float32 tensor."""
    return torch.as_tensor(judged_policy_actions(agent, pairs), dtype=torch.float32)


def action_mix(data: torch.Tensor, policy: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Per row one of: the data's action, the policy's, the data's plus noise, uniform (a quarter each)."""
    kind = torch.randint(0, 4, (len(data), 1), generator=generator)
    noisy = (data + NOISE_STD * torch.randn(data.shape, generator=generator)).clamp(-1, 1)
    uniform = torch.rand(data.shape, generator=generator) * 2 - 1
    return torch.where(
        kind == 0, data, torch.where(kind == 1, policy, torch.where(kind == 2, noisy, uniform))
    )


class HeldOut:
    """The held-out pairs with their 8 actions each and the teacher's Q and dQ/da, computed once."""

    def __init__(self, teacher, pairs: ProbePairs, seed: int = 0):
        generator = torch.Generator().manual_seed(seed)
        n, dim = pairs.actions.shape
        data = torch.as_tensor(pairs.actions, dtype=torch.float32)
        self.policy = policy_actions(teacher, pairs)
        noisy = (data[:, None] + NOISE_STD * torch.randn((n, 3, dim), generator=generator)).clamp(-1, 1)
        uniform = torch.rand((n, 3, dim), generator=generator) * 2 - 1
        self.actions = torch.cat([data[:, None], self.policy[:, None], noisy, uniform], dim=1)  # (n, 8, A)
        self.pairs = pairs
        self.teacher_q = self.q(lambda s, a, g: teacher_q(teacher, s, a, g))
        self.teacher_grad = self.grad(lambda s, a, g: teacher_q(teacher, s, a, g))

    def q(self, fn, chunk: int = 512) -> np.ndarray:
        """fn(s_obs, a, g_obs) at every pair's 8 actions, shape (n, 8)."""
        out = []
        obs, goals = self.pairs.observations, self.pairs.goals
        for start in range(0, len(obs), chunk):
            rows = slice(start, start + chunk)
            a = self.actions[rows]
            k = a.shape[1]
            s_rep, g_rep = np.repeat(obs[rows], k, axis=0), np.repeat(goals[rows], k, axis=0)
            with torch.no_grad():
                out.append(fn(s_rep, a.reshape(-1, a.shape[-1]), g_rep).float().reshape(-1, k))
        return torch.cat(out).numpy().astype(np.float64)

    def grad(self, fn, chunk: int = 512) -> np.ndarray:
        """d fn / da at the teacher policy's action, shape (n, A)."""
        out = []
        for start in range(0, len(self.policy), chunk):
            rows = slice(start, start + chunk)
            a = self.policy[rows].clone().requires_grad_(True)
            (grad,) = torch.autograd.grad(
                fn(self.pairs.observations[rows], a, self.pairs.goals[rows]).sum(), a
            )
            out.append(grad)
        return torch.cat(out).numpy().astype(np.float64)

    def score(self, fn) -> dict[str, float]:
        q, grad = self.q(fn), self.grad(fn)
        centred, teacher_centred = (
            q - q.mean(1, keepdims=True),
            self.teacher_q - self.teacher_q.mean(1, keepdims=True),
        )
        flat = centred.ravel()
        action_corr = (
            float(np.corrcoef(flat, teacher_centred.ravel())[0, 1]) if flat.std() > 0 else float("nan")
        )
        norms = np.linalg.norm(grad, axis=1) * np.linalg.norm(self.teacher_grad, axis=1) + 1e-12
        grad_cos = float(((grad * self.teacher_grad).sum(1) / norms).mean())
        return {
            "action_corr": action_corr,
            "grad_cos": grad_cos,
            "mse": float(((q - self.teacher_q) ** 2).mean()),
        }


def distil(name: str, teacher, dataset: Dataset, train: ProbePairs, held_out: HeldOut, args) -> list[dict]:
    preset, overrides = STUDENTS[name]
    config = build_config(overrides=[f"preset={preset}", f"seed={args.seed}", *overrides])
    torch.manual_seed(args.seed)
    student = build_agent(config, dataset, torch.device("cpu"))
    critic = student.critic
    optimiser = torch.optim.Adam(critic.parameters(), lr=config.iql.lr)
    generator = torch.Generator().manual_seed(args.seed)
    data_actions = torch.as_tensor(train.actions, dtype=torch.float32)
    train_policy = policy_actions(teacher, train)
    rng = np.random.default_rng(args.seed)

    def q1(s_obs, a, g_obs):
        return critic.q1(student.prepare(s_obs), a, student.prepare(g_obs))

    rows, clock, running = [], 0.0, []

    def score(update: int) -> None:
        row = {"student": name, "seed": args.seed, "update": update, "seconds": round(clock, 1)}
        row.update(held_out.score(q1))
        row["train_mse"] = float(np.mean(running)) if running else float("nan")
        running.clear()
        rows.append(row)

    score(0)
    for update in tqdm(range(1, args.updates + 1), desc=f"distil into {name}", unit="update"):
        start = time.perf_counter()
        idx = rng.integers(0, len(data_actions), size=args.batch_size)
        a = action_mix(data_actions[idx], train_policy[idx], generator)
        s_obs, g_obs = train.observations[idx], train.goals[idx]
        with torch.no_grad():
            target = teacher_q(teacher, s_obs, a, g_obs)
        out = critic(student.prepare(s_obs), a, student.prepare(g_obs)).float()
        loss = (out - target).square().mean(-1).sum()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(critic.parameters(), config.iql.grad_clip)
        optimiser.step()
        clock += time.perf_counter() - start
        running.append(loss.item() / 2)
        if update % args.every == 0:
            score(update)
    return rows


def plot(rows: list[dict], path: Path, teacher: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    styles = ["-", "--", ":", "-."]
    names = sorted({r["student"] for r in rows})
    seeds = sorted({int(r["seed"]) for r in rows})
    for c, name in enumerate(names):
        for seed in seeds:
            mine = [r for r in rows if r["student"] == name and int(r["seed"]) == seed]
            if not mine:
                continue
            style = dict(color=f"C{c}", ls=styles[seeds.index(seed) % 4], label=f"{name} (seed {seed})")
            updates = [int(r["update"]) for r in mine]
            axes[0].plot(updates, [float(r["action_corr"]) for r in mine], **style)
            axes[1].plot(updates, [float(r["grad_cos"]) for r in mine], **style)
    axes[0].set(xlabel="distillation updates", ylabel="held-out action correlation with the teacher")
    axes[1].set(xlabel="distillation updates", ylabel="cosine of dQ/da with the teacher's")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.5, 1)
    axes[1].legend(fontsize=8)
    fig.suptitle(f"Fresh critics distilled from the twin Q of {teacher}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument(
        "--teacher", type=Path, required=True, help="a run directory with checkpoints/latest.pt"
    )
    parser.add_argument(
        "--students", default="reference,token,mlp", help=f"comma-separated of {sorted(STUDENTS)}"
    )
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--every", type=int, default=250)
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pairs-per-episode", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("results/diagnostics/critic-distill.csv"))
    parser.add_argument("--plot", type=Path, default=None, help="a PNG of the two scores")
    args = parser.parse_args(argv)
    names = [n for n in args.students.split(",") if n]
    unknown = sorted(set(names) - set(STUDENTS))
    if unknown:
        parser.error(f"unknown students {unknown}; choose from {sorted(STUDENTS)}")
    checkpoint = args.teacher / "checkpoints" / "latest.pt"
    if not checkpoint.is_file():
        parser.error(f"--teacher {args.teacher}: no checkpoints/latest.pt")
    torch.set_num_threads(args.threads)
    teacher, saved = load_agent(checkpoint)
    print(f"teacher {args.teacher} at {int(saved['step']):,} updates")
    dataset = Dataset(args.dataset)
    train = probe_pairs(dataset, "train", args.pairs_per_episode, seed=args.seed)
    held_out = HeldOut(teacher, probe_pairs(dataset, "val", 32, seed=0))
    print(
        f"{len(train.actions)} training pairs, "
        f"{len(held_out.pairs.actions)} held-out pairs x {EVAL_ACTIONS} actions"
    )

    kept = []
    if args.out.exists():
        with args.out.open() as f:
            kept = list(csv.DictReader(f))
    rows = []
    for name in names:
        rows += distil(name, teacher, dataset, train, held_out, args)
        done = {(r["student"], str(r["seed"])) for r in rows}
        merged = [r for r in kept if (r["student"], r["seed"]) not in done] + rows
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with args.out.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=FIELDS)
            writer.writeheader()
            writer.writerows(merged)
        last = rows[-1]
        print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in last.items()})
    if args.plot:
        with args.out.open() as f:
            plot(list(csv.DictReader(f)), args.plot, str(args.teacher))
        print(f"wrote {args.plot}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
