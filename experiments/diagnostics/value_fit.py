"""Diagnosis (issue 17): does the EIT value network learn goal distances more slowly than the MLP, per update?

In the PPP-Cube-1 ladder EC-IQL's V orders held-out states by steps-to-goal less well than GCIQL's at
the same update count, and EC-IQL solves no task by 7,500 updates where GCIQL starts at about 10,000.
This script takes the bootstrapping, the critic and the actor out of the question: it trains each
agent's value network alone, by plain regression, on the hindsight value of the data's own trajectory,

    V*(s_i, g = s_j) = -(1 - gamma^k) / (1 - gamma),   k = steps until g's success test first holds,

on (i, j > i) pairs of the training episodes (j uniform, as policy goals are), with the agents' own
normalisation, optimiser settings (Adam, lr 3e-4, batch 512) and bfloat16 autocast. Every
``--every`` updates it scores V on held-out pairs with the training probes' metric (Spearman rank of V
against minus the steps to the goal, on the pairs whose goal is not reached at the next step). If the
EIT needs several times the updates of the MLP here too, the lag of the ladder is the network's
per-update learning speed, not the IQL losses, the relabelling or the normalisation they share.

    uv run python experiments/diagnostics/value_fit.py --dataset runs/datasets/ppp1-fb0e8e6b4254
    uv run python experiments/diagnostics/value_fit.py --dataset DIR --methods ec-iql --lr 1e-3
    uv run python experiments/diagnostics/value_fit.py --dataset runs/datasets/ppp3-... --updates 4000 \
        --seed 0|1 --out results/diagnostics/value-fit-ppp-cube-3.csv \
        --plot docs/results/diagnostics/value-fit-ppp-cube-3.png

``--network critic`` fits the twin critics instead, Q(s_i, a_i, g) at the data's own action (the same
target: the data's return from there), to see whether EC-IQL's AdaLN critic, whose blocks start as the
identity (so Q starts constant in s, a and g), is what holds its V back inside IQL, where V regresses
on the target critics; ``--set eit.critic_init=open --label "ec-iql Q (open)"`` fits the open-gated one,
``--set eit.critic_action=token --label "ec-iql Q (token)"`` the one that takes the action as a token.
``--actions zero`` feeds every critic the zero action (train and held-out): a critic that then fits as
fast as V is slowed by its action input, one that stays slow by something else it does not share with V.
``--head-norm off`` removes the LayerNorms of the critics' heads (the one other part V lacks).

Writes ``results/diagnostics/value-fit.csv`` (one row per method, learning rate and score; rows of
other settings are kept) and ``docs/results/diagnostics/value-fit.png`` (``--plot-only`` redraws it).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hecrl_agents.config import build_config
from hecrl_agents.diagnostics import ProbePairs, _spearman, probe_pairs
from hecrl_agents.train import build_agent
from hecrl_data.dataset import Dataset

PRESETS = {"gciql": "ppp-cube-state/gciql", "ec-iql": "ppp-cube-state/ec-iql"}
FIELDS = ["method", "lr", "seed", "update", "val_rank", "val_rank_far", "val_mse", "train_mse", "seconds"]


def hindsight_value(steps: np.ndarray, discount: float) -> np.ndarray:
    """The discounted return of -1 per step until the goal holds, k steps ahead."""
    return -(1.0 - discount ** steps.astype(np.float64)) / (1.0 - discount)


def predict(agent, network: str, s: torch.Tensor, a: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """V(s, g), or both critics' Q_k(s, a, g) with shape (2, B)."""
    with agent.autocast():
        return (agent.value(s, g) if network == "value" else agent.critic(s, a, g)).float()


def evaluate(
    agent, network: str, pairs: ProbePairs, targets: np.ndarray, chunk: int = 2048, zero_actions=False
) -> dict[str, float]:
    """Held-out scores of V, or of Q_1 at the data's action (the probes' ``q_data``)."""
    values = []
    for start in range(0, len(targets), chunk):
        rows = slice(start, start + chunk)
        s, g = agent.prepare(pairs.observations[rows]), agent.prepare(pairs.goals[rows])
        a = torch.as_tensor(pairs.actions[rows], dtype=torch.float32)
        if zero_actions:
            a = torch.zeros_like(a)
        with torch.no_grad():
            out = predict(agent, network, s, a, g)
        values.append(out if network == "value" else out[0])
    v = torch.cat(values).numpy().astype(np.float64)
    far = pairs.steps_to_goal > 1
    return {
        "val_rank": _spearman(v, -pairs.steps_to_goal),
        "val_rank_far": _spearman(v[far], -pairs.steps_to_goal[far]),
        "val_mse": float(np.mean((v - targets) ** 2)),
    }


def fit(method: str, dataset: Dataset, train: ProbePairs, val: ProbePairs, args) -> list[dict]:
    config = build_config(overrides=[f"preset={PRESETS[method]}", f"seed={args.seed}", *args.set])
    torch.manual_seed(args.seed)
    agent = build_agent(config, dataset, torch.device("cpu"))
    lr = args.lr if args.lr is not None else config.iql.lr
    network = agent.value if args.network == "value" else agent.critic
    if (
        args.head_norm == "off"
    ):  # the critics' heads are [Linear -> GELU -> LayerNorm] x 3 -> Linear; V's lack the LNs
        for head in [
            m.head for m in network.modules() if isinstance(getattr(m, "head", None), torch.nn.Sequential)
        ]:
            for i, layer in enumerate(head):
                if isinstance(layer, torch.nn.LayerNorm):
                    head[i] = torch.nn.Identity()
    optimiser = torch.optim.Adam(network.parameters(), lr=lr)
    discount = config.iql.discount
    y_train = torch.as_tensor(hindsight_value(train.steps_to_goal, discount), dtype=torch.float32)
    y_val = hindsight_value(val.steps_to_goal, discount)
    s_all, g_all = agent.prepare(train.observations), agent.prepare(train.goals)
    a_all = torch.as_tensor(train.actions, dtype=torch.float32)
    if args.actions == "zero":
        a_all = torch.zeros_like(a_all)
    name = args.label or (method if args.network == "value" else f"{method} Q")
    rng = np.random.default_rng(args.seed)
    rows, clock, running = [], 0.0, []

    def score(update: int) -> None:
        row = {"method": name, "lr": lr, "seed": args.seed, "update": update, "seconds": round(clock, 1)}
        row.update(evaluate(agent, args.network, val, y_val, zero_actions=args.actions == "zero"))
        row["train_mse"] = float(np.mean(running)) if running else float("nan")
        running.clear()
        rows.append(row)

    score(0)
    for update in tqdm(range(1, args.updates + 1), desc=f"{args.network} fit {name}", unit="update"):
        start = time.perf_counter()
        idx = torch.as_tensor(rng.integers(0, len(y_train), size=args.batch_size))
        out = predict(agent, args.network, s_all[idx], a_all[idx], g_all[idx])
        # the critics' loss sums the two MSEs (spec/agents.md 1.3 b); report the per-critic mean
        loss = (out - y_train[idx]).square().mean(-1).sum()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(network.parameters(), config.iql.grad_clip)
        optimiser.step()
        clock += time.perf_counter() - start
        running.append(loss.item() / (1 if args.network == "value" else 2))
        if update % args.every == 0:
            score(update)
    return rows


def read_rows(path: Path) -> list[dict]:
    """The CSV's rows with numbers as numbers."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    numeric = ("lr", "val_rank", "val_rank_far", "val_mse", "train_mse", "seconds")
    return [
        {**r, "update": int(r["update"]), "seed": int(r["seed"]), **{k: float(r[k]) for k in numeric}}
        for r in rows
    ]


def plot(rows: list[dict], path: Path, env: str = "") -> None:
    """One colour per (method, lr), one line style per seed; the legend beside the panels, once."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    curves = sorted({(r["method"], r["lr"]) for r in rows})
    seeds = sorted({r["seed"] for r in rows})
    colours = plt.get_cmap("tab20" if len(curves) > 10 else "tab10")
    styles = ["-", "--", ":", "-."]
    for c, (method, lr) in enumerate(curves):
        lrs = {r["lr"] for r in rows if r["method"] == method}
        name = method + (f" (lr {lr:g})" if len(lrs) > 1 or lr != 3e-4 else "")
        for seed in seeds:
            mine = [r for r in rows if (r["method"], r["lr"], r["seed"]) == (method, lr, seed)]
            if not mine:
                continue
            style = dict(color=colours(c % colours.N), ls=styles[seeds.index(seed) % len(styles)], lw=1.4)
            first = seed == min(r["seed"] for r in rows if (r["method"], r["lr"]) == (method, lr))
            updates = [r["update"] for r in mine]
            axes[0].plot(updates, [r["val_rank_far"] for r in mine], label=name if first else None, **style)
            axes[1].plot(updates, [r["val_mse"] for r in mine], **style)
            axes[1].plot(
                updates[1:], [r["train_mse"] for r in mine[1:]], **{**style, "lw": 0.8, "alpha": 0.35}
            )
    xlabel = "updates (one network alone, regression)"
    words = ["solid", "dashed", "dotted", "dash-dot"]
    seed_note = ", ".join(f"{words[i % len(words)]}: seed {seed}" for i, seed in enumerate(seeds))
    axes[0].set(xlabel=xlabel, ylabel="held-out rank, far pairs", ylim=(0, 1))
    axes[1].set(xlabel=xlabel, ylabel="MSE to V* (faint: training batches)", yscale="log")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.legend(loc="center left", bbox_to_anchor=(0.78, 0.5), fontsize=8, title=seed_note)
    title = "V (or Q at the data's action) fitted to the hindsight value of the data's own trajectory"
    fig.suptitle(f"{title} ({env})" if env else title)
    fig.tight_layout(rect=(0, 0, 0.78, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", help="a dataset directory (hecrl-collect, hecrl-sweep); needed to fit")
    parser.add_argument("--methods", default="gciql,ec-iql", help="comma-separated: gciql, ec-iql")
    parser.add_argument("--updates", type=int, default=3000)
    parser.add_argument("--every", type=int, default=250)
    parser.add_argument(
        "--network",
        choices=("value", "critic"),
        default="value",
        help="fit V(s, g), or the twin critics Q(s, a, g) at the data's action (rows named 'METHOD Q')",
    )
    parser.add_argument(
        "--actions",
        choices=["data", "zero"],
        default="data",
        help="the critics' action input (--network critic)",
    )
    parser.add_argument(
        "--head-norm", choices=["on", "off"], default="on", help="off: the heads without their LayerNorms"
    )
    parser.add_argument("--set", nargs="*", default=[], help="config overrides, e.g. eit.critic_init=open")
    parser.add_argument("--label", default=None, help="the rows' method name (one method only)")
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--lr", type=float, default=None, help="default: the preset's (3e-4)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pairs-per-episode", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="results/diagnostics/value-fit.csv")
    parser.add_argument("--plot", default="docs/results/diagnostics/value-fit.png")
    parser.add_argument("--plot-only", action="store_true", help="redraw the plot from --out, fit nothing")
    parser.add_argument("--env-label", default="", help="the plot title's env (default: the dataset's)")
    args = parser.parse_args()
    if args.plot_only:
        plot(read_rows(Path(args.out)), Path(args.plot), args.env_label)
        print(f"wrote {args.plot}")
        return
    methods = [m for m in args.methods.split(",") if m]
    if args.label and len(methods) != 1:
        parser.error("--label names the rows of one method: give --methods one method")
    unknown = sorted(set(methods) - set(PRESETS))
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {sorted(PRESETS)}")
    if args.dataset is None or not Path(args.dataset).is_dir():
        parser.error(f"--dataset {args.dataset}: no such directory")
    torch.set_num_threads(args.threads)
    dataset = Dataset(args.dataset)
    print("building pairs (steps to goal by the env's success test) ...")
    train = probe_pairs(dataset, "train", args.pairs_per_episode, seed=args.seed)
    val = probe_pairs(dataset, "val", 32, seed=0)  # the training probes' pairs
    print(f"{len(train.steps_to_goal)} training pairs, {len(val.steps_to_goal)} held-out pairs")

    out = Path(args.out)
    kept = []
    if out.exists():  # keep the rows of other (method, lr, seed) runs
        with out.open() as f:
            kept = [r for r in csv.DictReader(f)]
    rows = []
    for method in methods:
        rows += fit(method, dataset, train, val, args)
    done = {(r["method"], float(r["lr"]), int(r["seed"])) for r in rows}
    kept = [r for r in kept if (r["method"], float(r["lr"]), int(r["seed"])) not in done]
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(kept + rows)
    env = args.env_label or str(dataset.metadata.get("env_id", "")).split(":")[-1]
    plot(read_rows(out), Path(args.plot), env)
    for r in rows:
        if r["update"] % (4 * args.every) == 0 or r["update"] == args.updates:
            print({k: (round(v, 3) if isinstance(v, float) and k != "lr" else v) for k, v in r.items()})
    print(f"wrote {out} and {args.plot}")


if __name__ == "__main__":
    main()
