"""Diagnosis (issue 17, row c): are an EC-SGIQL checkpoint's subgoals in the dataset's distribution?

The factoredness metric (modified cubes per subgoal) only means something if the subgoals are states
the data could hold: a diffuser that has not converged can move "few cubes" by producing noise. This
script draws (s, g) pairs from held-out episodes exactly as training draws them (policy goal a uniform
future frame, data subgoal the frame min(i + K, goal), K the run's ``subgoal_steps``) and compares, per
source, the subgoals with the data's own:

- ``data``: the dataset's subgoal frame for the pair (the reference);
- ``<label> samples``: every raw candidate of the subgoal model (the diffuser's N samples; the AWR
  model's one output);
- ``<label> chosen``: the candidate Algorithm 1 picks among those same ``--samples`` candidates (the
  agent's own N is 256 on PPP-Cube; ``--samples 256`` reproduces its choice, at 16x the sampling cost).

Per source: modified cubes (matched by identity, moved beyond 4 mm, as in ``hecrl_agents.generalisation``),
the cubes' heights z' (10 z; a cube resting on the table has z' = 0.2), and the distance from each
subgoal to its nearest dataset frame (training split; the entities' position, yaw and gripper features in
the agent's normalised units, identity one-hots left out): a subgoal far from every frame the data
holds is out of distribution. With ``--run RUN_DIR`` the figure adds the run's diffuser (or AWR) loss
from its TensorBoard log.

    uv run python experiments/diagnostics/subgoal_distribution.py --dataset runs/datasets/ppp3-... \
        --checkpoint EC-Diffusion=runs/.../ec-sgiql/seed_0/checkpoints/latest.pt \
        --checkpoint EC-AWR=runs/.../ec-sgiql-awr/seed_0/checkpoints/latest.pt \
        --out results/diagnostics/subgoal-distribution-ppp-cube-3.csv \
        --plot docs/results/diagnostics/subgoal-distribution-ppp-cube-3.png

Writes one CSV row per source and the PNG (histograms of modified cubes, heights and nearest-frame
distances, a top view of cube positions, and the loss curves).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import torch

from hecrl_agents.generalisation import modified_entities
from hecrl_agents.train import load_agent
from hecrl_data.dataset import Dataset
from hecrl_data.sampler import GoalConditionedSampler, SamplerConfig

FEATURES = slice(0, 6)  # position (3), cos/sin yaw, gripper opening (cubes: 0); identities left out
FIELDS = [
    "source",
    "update",
    "subgoals",
    "modified_cubes",
    "modified_cubes_std",
    "histogram",
    "cube_z_median",
    "cube_z_off_table",
    "nearest_frame_median",
    "nearest_frame_p90",
]


def data_pairs(dataset: Dataset, subgoal_steps: int, pairs: int, seed: int) -> dict[str, np.ndarray]:
    """(s, g, data subgoal) rows of held-out episodes, drawn as the training sampler draws them."""
    sampler = GoalConditionedSampler(
        dataset, SamplerConfig(batch_size=pairs, subgoal_steps=subgoal_steps), split="val", seed=seed
    )
    batch = sampler.sample()
    sampler.close()
    return {"s": batch["observations"], "g": batch["policy_goals"], "sub": batch["subgoals"]}


def reference_frames(dataset: Dataset, frames: int, seed: int) -> np.ndarray:
    """A random subsample of the training split's frames, (frames, M, F)."""
    rng = np.random.default_rng(seed)
    chunks = [dataset.episode(i, "train")["observations/observation"] for i in dataset.episodes("train")]
    every = np.concatenate(chunks)
    return every[rng.choice(len(every), size=min(frames, len(every)), replace=False)]


def nearest_distance(agent, subgoals: np.ndarray, frames: torch.Tensor) -> np.ndarray:
    """Distance of each subgoal (S, M, F) to its nearest reference frame, normalised non-identity features."""
    x = agent.prepare(subgoals)[..., FEATURES].flatten(1).float()
    out = [torch.cdist(chunk, frames).min(dim=1).values for chunk in x.split(512)]
    return torch.cat(out).numpy()


def describe(
    source: str, update: int, s: np.ndarray, subgoals: np.ndarray, distances: np.ndarray
) -> tuple[dict, dict]:
    """One CSV row, and the raw arrays the figure draws. ``subgoals``: (S, M, F), ``s``: their states."""
    counts = np.array([modified_entities(sub, obs) for sub, obs in zip(subgoals, s, strict=True)])
    z = subgoals[:, 1:, 2].ravel()
    row = {
        "source": source,
        "update": update,
        "subgoals": len(subgoals),
        "modified_cubes": round(float(counts.mean()), 3),
        "modified_cubes_std": round(float(counts.std()), 3),
        "histogram": " ".join(str(c) for c in np.bincount(counts, minlength=s.shape[1])),
        "cube_z_median": round(float(np.median(z)), 3),
        "cube_z_off_table": round(float(np.mean((z < 0.1) | (z > 3.0))), 3),
        "nearest_frame_median": round(float(np.median(distances)), 3),
        "nearest_frame_p90": round(float(np.quantile(distances, 0.9)), 3),
    }
    return row, {"counts": counts, "z": z, "distances": distances, "xy": subgoals[:, 1:, :2].reshape(-1, 2)}


@torch.no_grad()
def checkpoint_subgoals(
    agent, s: np.ndarray, g: np.ndarray, samples: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw candidates (P, N, M, F), the chosen subgoal (P, M, F) and their states repeated (P N, M, F).
    Selection runs over the same ``samples`` candidates (the agent's num_samples is set to it)."""
    agent.sgiql.num_samples = samples
    sn, gn = agent.prepare(s), agent.prepare(g)
    rows = np.arange(len(s))
    agent.reset_episode(rows, rows)
    chosen, info = agent.propose_subgoals(sn, gn, rows)
    raw = info.get("candidates", chosen[:, None])  # the AWR model: its one output
    unnorm = agent.normalizer.unnormalize
    return unnorm(raw).numpy(), unnorm(chosen).numpy(), np.repeat(s, raw.shape[1], axis=0)


def loss_curve(run: Path) -> tuple[str, np.ndarray] | None:
    """The subgoal model's training loss (step, value) from the run's TensorBoard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    points = {}
    for events in sorted((run / "tensorboard").glob("events.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in ("train/diffuser/loss", "train/goal_actor/loss"):
            if tag in acc.Tags()["scalars"]:
                for event in acc.Scalars(tag):
                    points[event.step] = (tag, event.value)
    if not points:
        return None
    steps = sorted(points)
    return points[steps[0]][0], np.array([[k, points[k][1]] for k in steps])


def plot(path: Path, arrays: dict[str, dict], losses: dict[str, tuple[str, np.ndarray]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 5 if losses else 4
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 3.8))
    names = list(arrays)
    colours = {name: f"C{k}" for k, name in enumerate(names)}  # one colour per source in every panel
    m = max(int(a["counts"].max()) for a in arrays.values()) + 1
    width = 0.8 / len(names)
    for k, name in enumerate(names):
        hist = np.bincount(arrays[name]["counts"], minlength=m) / len(arrays[name]["counts"])
        axes[0].bar(np.arange(m) + k * width, hist, width, label=name, color=colours[name])
    axes[0].set_xticks(np.arange(m) + 0.4 - width / 2, [str(k) for k in range(m)])
    axes[0].set(xlabel="modified cubes", ylabel="fraction of subgoals", title="cubes moved (> 4 mm)")
    axes[0].legend(fontsize=7)
    edges = np.linspace(0, 3.0, 61)
    for name in names:
        axes[1].hist(
            np.clip(arrays[name]["z"], 0, 3.0),
            bins=edges,
            histtype="step",
            density=True,
            label=name,
            color=colours[name],
        )
    axes[1].set(xlabel="cube height z' (table: 0.2)", ylabel="density", yscale="log", title="cube heights")
    top = max(np.quantile(a["distances"], 0.99) for a in arrays.values())
    for name in names:
        d = arrays[name]["distances"]
        axes[2].hist(
            np.clip(d, 0, top),
            bins=50,
            range=(0, top),
            histtype="step",
            density=True,
            label=name,
            color=colours[name],
        )
    axes[2].set(
        xlabel="distance to nearest dataset frame (normalised)", ylabel="density", title="in distribution?"
    )
    data_xy = arrays["data"]["xy"]
    low, high = data_xy.min(axis=0) - 1.0, data_xy.max(axis=0) + 1.0  # the data's area; outliers counted
    outside = 0
    for name in names:
        if name == "data" or name.endswith("samples"):
            xy = arrays[name]["xy"]
            outside += int((np.any(xy < low, axis=1) | np.any(xy > high, axis=1)).sum())
            axes[3].scatter(xy[:, 0], xy[:, 1], s=2, alpha=0.3, label=name, color=colours[name])
    axes[3].set(
        xlabel="x'",
        ylabel="y'",
        xlim=(low[0], high[0]),
        ylim=(low[1], high[1]),
        title=f"cube positions, top view ({outside} beyond the axes)",
    )
    axes[3].legend(fontsize=7, markerscale=4)
    if losses:
        for label, (tag, curve) in losses.items():
            width = max(1, len(curve) // 50)  # a running mean over about 2% of the run
            smooth = np.convolve(curve[:, 1], np.ones(width) / width, mode="valid")
            axes[4].plot(curve[width - 1 :, 0], smooth, label=f"{label} ({tag.removeprefix('train/')})")
        axes[4].set(xlabel="update", ylabel="training loss", yscale="log", title="subgoal model loss")
        axes[4].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", required=True)
    parser.add_argument(
        "--checkpoint", action="append", required=True, metavar="LABEL=PATH", help="repeat for several"
    )
    parser.add_argument("--pairs", type=int, default=400)
    parser.add_argument("--samples", type=int, default=16, help="diffusion candidates per pair")
    parser.add_argument("--frames", type=int, default=50_000, help="reference frames for nearest distances")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/diagnostics/subgoal-distribution.csv")
    parser.add_argument("--plot", default="docs/results/diagnostics/subgoal-distribution.png")
    args = parser.parse_args()
    torch.set_grad_enabled(False)
    dataset = Dataset(args.dataset)
    checkpoints = []
    for item in args.checkpoint:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            parser.error(f"--checkpoint {item!r}: expected LABEL=PATH")
        agent, saved = load_agent(path)
        if not hasattr(agent, "propose_subgoals"):
            parser.error(f"--checkpoint {path}: {type(agent).__name__} has no subgoal model (EC-SGIQL only)")
        checkpoints.append((label, Path(path), agent, saved))
    subgoal_steps = checkpoints[0][3]["config"]["subgoal_steps"]
    pairs = data_pairs(dataset, subgoal_steps, args.pairs, args.seed)
    frames = reference_frames(dataset, args.frames, args.seed)
    first = checkpoints[0][2]
    rows, arrays, losses = [], {}, {}
    reference = first.prepare(frames)[..., FEATURES].flatten(1).float()
    row, arrays["data"] = describe(
        "data", 0, pairs["s"], pairs["sub"], nearest_distance(first, pairs["sub"], reference)
    )
    rows.append(row)
    for label, path, agent, saved in checkpoints:
        reference = agent.prepare(frames)[..., FEATURES].flatten(1).float()
        raw, chosen, s_rep = checkpoint_subgoals(agent, pairs["s"], pairs["g"], args.samples)
        flat = raw.reshape(-1, *raw.shape[2:])
        step = int(saved.get("step", 0))
        for name, subs, states in (
            (f"{label} samples", flat, s_rep),
            (f"{label} chosen", chosen, pairs["s"]),
        ):
            if name.endswith("chosen") and raw.shape[1] == 1:
                continue  # the AWR model's one output is its choice
            row, arrays[name] = describe(name, step, states, subs, nearest_distance(agent, subs, reference))
            rows.append(row)
        run = next((d for d in (path.parent, path.parent.parent) if (d / "tensorboard").is_dir()), None)
        curve = None if run is None else loss_curve(run)
        if curve is not None:
            losses[label] = curve
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    for row in rows:
        print(", ".join(f"{k} {row[k]}" for k in FIELDS))
    updates = ", ".join(
        label if f"{int(saved.get('step', 0)):,}" in label else f"{label} {int(saved.get('step', 0)):,}"
        for label, _, _, saved in checkpoints
    )
    plot(Path(args.plot), arrays, losses, f"{dataset.env_id}: subgoals against the data (updates: {updates})")
    print(f"wrote {out} and {args.plot}")


if __name__ == "__main__":
    main()
