"""Diagnosis (issue 17): V and Q of an IQL-family agent, probed on held-out pairs every few hundred updates.

The ladder probes its agents every 2,500 updates, beside each evaluation. On PPP-Cube-2 EC-IQL's V orders
held-out far goals much worse than GCIQL's at the same updates (0.32 against 0.54 at 2,500), although the
EIT value network fitted alone is level with the MLP there from 1,500 updates (``value_fit.py``). Inside
IQL, V regresses on the target critics, and EC-IQL's critic starts as a constant (its AdaLN blocks are the
identity at initialisation). This script trains one agent with its own update (the preset's losses,
sampler and batch, compiled where the trainer would compile it) and no rollouts, and records the
training probes (``hecrl_agents.diagnostics``: V's and Q1's held-out rank, BC error, Q's action gradient)
every ``--every`` updates, so the lag can be read update by update and a switch (``--set
eit.critic_init=open``, ``--set eit.critic_action=token``) compared with the reference.

    uv run python experiments/diagnostics/iql_probe.py --dataset runs/datasets/ppp2-e99a32ff7b97 \\
        --preset ppp-cube-state/ec-iql --set eit.critic_init=open --label "EC-IQL, open critic" \\
        --updates 5000 --out results/diagnostics/iql-probe-ppp-cube-2.csv \\
        --plot docs/results/diagnostics/iql-probe-ppp-cube-2.png

Rows of other (label, seed) runs in ``--out`` are kept and the plot shows them all; runs at the same time
should write separate files (concatenated afterwards, then ``--plot-only``), as the CSV is rewritten whole.

``--critic-from PRESET`` / ``--value-from PRESET`` swap one network for another preset's (built for the
same dataset and seed, with its own optimiser and, for the critic, its own target copy): EC-IQL with
GCIQL's MLP critic, or GCIQL with EC-IQL's EIT critic, says which of the two networks holds V back inside
IQL. Both agents normalise observations with the same per-element statistics, so only the layout differs
(an MLP takes the flattened entity array, an EIT the (M, F) array); ``Reshaped`` adapts it.
``--value-goals 0,1,0`` draws V's and Q's goals as ``value_fit.py`` draws its pairs (a uniform future
frame, no next-frame share).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import torch
from tqdm import tqdm

from hecrl_agents.compiled import compile_agent, should_compile
from hecrl_agents.config import build_config
from hecrl_agents.diagnostics import probe, probe_pairs
from hecrl_agents.train import Trainer, build_agent
from hecrl_data.sampler import GoalDistribution

PROBES = ["value_rank_far", "q_rank_far", "value_rank", "bc_mse", "q_action_grad"]
LOSSES = {"value_loss": "value/loss", "critic_loss": "critic/loss"}  # CSV column: training metric
FIELDS = ["label", "preset", "settings", "seed", "update", "seconds", *PROBES, "value_loss", "critic_loss"]


class Reshaped(torch.nn.Module):
    """A value or critic network given observations and goals in the layout it was built for."""

    def __init__(self, net: torch.nn.Module, obs_shape: tuple[int, ...]):
        super().__init__()
        self.net, self.obs_shape = net, tuple(obs_shape)

    def _obs(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(x.shape[0], *self.obs_shape)

    def forward(self, s: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:  # (s, g) or (s, a, g)
        return self.net(self._obs(s), *rest[:-1], self._obs(rest[-1]))

    def q1(self, s: torch.Tensor, a: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return self.net.q1(self._obs(s), a, self._obs(g))


def swap_networks(agent, trainer: Trainer, args, observations) -> None:
    """Put another preset's value and/or critic network (and its optimiser) into ``agent``."""
    for network, preset in (("value", args.value_from), ("critic", args.critic_from)):
        if preset is None:
            continue
        overrides = [f"preset={preset}", f"dataset={args.dataset}", f"seed={args.seed}"]
        donor_config = build_config(overrides=[*overrides, "out=runs/diagnostics/iql-probe"])
        donor = build_agent(donor_config, trainer.dataset, torch.device("cpu"), store=trainer.sampler.store)
        # the donor's per-sample input layout: (M * F,) for an MLP, (M, F) for an EIT
        shape = tuple(donor.prepare(observations[:1]).shape[1:])
        setattr(agent, network, Reshaped(getattr(donor, network), shape))
        if network == "critic":
            agent.target_critic = Reshaped(donor.target_critic, shape)
        agent.optimizers[network] = donor.optimizers[network]


def run(args) -> list[dict]:
    overrides = [f"preset={args.preset}", f"dataset={args.dataset}", f"seed={args.seed}"]
    overrides += [f"steps={args.updates}", "out=runs/diagnostics/iql-probe", *args.set]
    config = build_config(overrides=overrides)
    torch.manual_seed(config.seed)
    trainer = Trainer(config)
    if args.value_goals is not None:  # (p_next, p_future, p_random) of V's and Q's relabelled goals
        p_next, p_future, p_random = (float(p) for p in args.value_goals.split(","))
        trainer.sampler.config.value_goals = GoalDistribution(p_next, p_future, p_random)
    agent = trainer.agent
    pairs = probe_pairs(trainer.dataset, "val", pairs_per_episode=32, seed=0)  # the trainer's pairs
    swap_networks(agent, trainer, args, pairs.observations)
    if should_compile(config.compile, config.steps, config.agent):
        compile_agent(agent)
    rows, clock, losses = [], 0.0, {key: [] for key in LOSSES}
    swaps = [f"{net}-from={p}" for net, p in (("value", args.value_from), ("critic", args.critic_from)) if p]
    goals = [f"value-goals={args.value_goals}"] if args.value_goals else []
    settings = " ".join([*args.set, *swaps, *goals])

    def record(update: int) -> None:
        row = {"label": args.label, "preset": args.preset, "settings": settings}
        row.update(seed=config.seed, update=update, seconds=round(clock, 1))
        got = probe(agent, pairs)
        row.update({k: round(got[k], 4) if k in got else "" for k in PROBES})  # HIQL: V's probes only
        for key, values in losses.items():
            row[key] = round(sum(values) / len(values), 4) if values else ""
            values.clear()
        rows.append(row)
        write(args, rows)

    record(0)
    for update in tqdm(range(1, args.updates + 1), desc=args.label, unit="update"):
        start = time.perf_counter()
        metrics = agent.update(trainer.sampler.sample())
        clock += time.perf_counter() - start
        for key, name in LOSSES.items():
            if name in metrics:
                losses[key].append(float(metrics[name]))
        if update % args.every == 0:
            record(update)
    return rows


def write(args, rows: list[dict]) -> None:
    """This run's rows after those of other (label, seed) runs already in ``--out``."""
    out = Path(args.out)
    mine = {(r["label"], str(r["seed"])) for r in rows}
    kept = []
    if out.exists():
        with out.open() as f:
            kept = [r for r in csv.DictReader(f) if (r["label"], r["seed"]) not in mine]
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(kept + rows)


def plot(out: Path, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with out.open() as f:
        rows = list(csv.DictReader(f))
    fig, axes = plt.subplots(1, 2, figsize=(13.5, 4.2), sharey=True)
    labels = sorted({r["label"] for r in rows})
    seeds = sorted({r["seed"] for r in rows})
    for key in sorted({(r["label"], r["seed"]) for r in rows}):
        mine = [r for r in rows if (r["label"], r["seed"]) == key]
        steps = [int(r["update"]) for r in mine]
        label = key[0] if len(seeds) == 1 else f"{key[0]} (seed {key[1]})"
        style = {"color": f"C{labels.index(key[0])}", "ls": ("-", "--", ":", "-.")[seeds.index(key[1]) % 4]}
        for ax, probe_key in zip(axes, ("value_rank_far", "q_rank_far"), strict=True):
            values = [float(r[probe_key]) if r[probe_key] not in ("", "nan") else float("nan") for r in mine]
            ax.plot(steps, values, label=label, **style)
    axes[0].set(xlabel="updates (IQL)", ylabel="held-out rank, far pairs", title="V(s, g)", ylim=(0, 1))
    axes[1].set(xlabel="updates (IQL)", title="Q1(s, a_data, g)")
    fig.legend(
        *axes[0].get_legend_handles_labels(), loc="center left", bbox_to_anchor=(0.74, 0.5), fontsize=8
    )
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 0.74, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", help="a dataset directory with validation episodes; needed to train")
    parser.add_argument("--preset", default="ppp-cube-state/ec-iql")
    parser.add_argument("--set", nargs="*", default=[], help="config overrides, e.g. eit.critic_init=open")
    parser.add_argument("--critic-from", default=None, help="train another preset's critic in its place")
    parser.add_argument("--value-from", default=None, help="train another preset's V in its place")
    parser.add_argument(
        "--value-goals",
        default=None,
        help="p_next,p_future,p_random of the value goals (default: the paper's 0.2,0.8,0; fit-alone: 0,1,0)",
    )
    parser.add_argument("--label", default=None, help="the run's name in the CSV and plot (default: preset)")
    parser.add_argument("--updates", type=int, default=5000)
    parser.add_argument("--every", type=int, default=250)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="results/diagnostics/iql-probe.csv")
    parser.add_argument("--plot", default="docs/results/diagnostics/iql-probe.png")
    parser.add_argument("--title", default="Probes inside IQL training (held-out pairs)")
    parser.add_argument("--plot-only", action="store_true", help="redraw the plot from --out, train nothing")
    args = parser.parse_args()
    args.label = args.label or args.preset
    if args.value_goals is not None:
        try:
            probabilities = [float(p) for p in args.value_goals.split(",")]
            if len(probabilities) != 3:
                raise ValueError("give three numbers p_next,p_future,p_random")
            GoalDistribution(*probabilities)
        except ValueError as error:
            parser.error(f"--value-goals {args.value_goals}: {error}")
    if not args.plot_only:
        if args.dataset is None or not Path(args.dataset).is_dir():
            parser.error(f"--dataset {args.dataset}: no such directory")
        if args.every < 1 or args.updates < args.every:
            parser.error("--every must be at least 1 and at most --updates")
        torch.set_num_threads(args.threads)
        for row in run(args):
            if row["update"] % (4 * args.every) == 0 or row["update"] == args.updates:
                print({k: row[k] for k in ("update", "seconds", "value_rank_far", "q_rank_far")})
    plot(Path(args.out), Path(args.plot), args.title)
    print(f"wrote {args.out} and {args.plot}")


if __name__ == "__main__":
    main()
