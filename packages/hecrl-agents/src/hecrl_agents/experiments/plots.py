"""The report's figures (matplotlib, written as PNG without a display).

- ``curve_plot``: success against updates per method, the mean over seeds with a ± 1 std band over the
  updates every seed reached (dashed on where two or more seeds went further), and each seed as a thin
  line to its own last evaluation;
- ``generalisation_plot``: success against the object count, ± 1 std, the paper's means dashed;
- ``factoredness_plot``: the share of subgoals that modify 0, 1, 2, ... cubes, per method;
- ``training_plot``: the logged training scalars (losses, values), one panel each.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hecrl_agents.experiments.stats import common_steps, seeds_text


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def curve_plot(
    series: dict[str, list[dict[int, float]]],
    path: Path,
    ylabel: str,
    title: str,
    colors: dict[str, str] | None = None,
) -> Path:
    """``series``: method label -> one {updates: value} per seed; ``colors``: label -> matplotlib colour
    (default: C0, C1, ... in order). The mean is solid with a ± 1 std band over the updates every seed
    reached, and goes on dashed over the later updates that two or more seeds reached (runs in progress
    stop at different updates), so a seed that stopped early does not end its method's curve there."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for i, (label, curves) in enumerate(series.items()):
        color = (colors or {}).get(label, f"C{i % 10}")
        steps = common_steps(curves)
        if not steps:
            continue
        matrix = np.array([[c[s] for s in steps] for c in curves])
        mean, std = matrix.mean(axis=0), matrix.std(axis=0)
        for curve in curves:  # each seed to its own last evaluation, beyond the steps all seeds share
            own = sorted(curve)
            ax.plot(own, [curve[s] for s in own], color=color, alpha=0.35, linewidth=0.8)
        ax.plot(
            steps, mean, color=color, marker="o", markersize=3, label=f"{label} ({seeds_text(len(curves))})"
        )
        if len(curves) > 1:
            ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, linewidth=0)
        later = partial_mean(curves, after=steps[-1])
        if later:
            ax.plot(
                [steps[-1], *later], [mean[-1], *later.values()], color=color, linestyle="--", linewidth=1.2
            )
    ax.set_xlabel("gradient updates")
    ax.set_ylabel(ylabel)
    if "%" in ylabel:
        ax.set_ylim(-2, 102)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def partial_mean(curves: list[dict[int, float]], after: int) -> dict[int, float]:
    """The mean over the seeds evaluated at each update past ``after``, while two or more were."""
    if len(curves) < 2:
        return {}
    later: dict[int, float] = {}
    for step in sorted({s for c in curves for s in c if s > after}):
        values = [c[step] for c in curves if step in c]
        if len(values) < 2:
            break
        later[step] = float(np.mean(values))
    return later


def training_plot(series: dict[str, dict[str, list[dict[int, float]]]], path: Path, title: str) -> Path:
    """One panel per training scalar (``series``: tag -> label -> per-seed curves), mean over seeds."""
    plt = _pyplot()
    columns = min(3, len(series))
    rows = -(-len(series) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.4 * columns, 2.6 * rows), squeeze=False)
    labels = list(dict.fromkeys(label for per_tag in series.values() for label in per_tag))
    for ax, (tag, per_label) in zip(axes.flat, series.items(), strict=False):
        for label, curves in per_label.items():
            steps = common_steps(curves)
            if steps:
                mean = np.array([[c[s] for s in steps] for c in curves]).mean(axis=0)
                ax.plot(steps, mean, color=f"C{labels.index(label) % 10}", label=label, linewidth=1)
        ax.set_title(tag, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(series) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def generalisation_plot(
    series: dict[str, dict[int, tuple[float, float]]],
    paper: dict[str, dict[int, float]],
    path: Path,
    ylabel: str,
    title: str,
) -> Path:
    """``series``: label -> {objects: (mean, std)}; ``paper``: label -> {objects: the paper's mean}."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for i, (label, points) in enumerate(series.items()):
        color = f"C{i % 10}"
        counts = sorted(points)
        means = [points[n][0] for n in counts]
        stds = [points[n][1] for n in counts]
        ax.errorbar(counts, means, yerr=stds, color=color, marker="o", capsize=3, label=f"{label} (ours)")
        if paper.get(label):
            known = sorted(paper[label])
            ax.plot(
                known,
                [paper[label][n] for n in known],
                color=color,
                linestyle="--",
                marker="x",
                label=f"{label} (paper)",
            )
    ax.set_xlabel("objects at evaluation")
    ax.set_ylabel(ylabel)
    if "%" in ylabel:
        ax.set_ylim(-2, 102)
    ax.set_xticks(sorted({n for points in series.values() for n in points}))
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def factoredness_plot(
    histograms: dict[str, list[int]], means: dict[str, float], path: Path, title: str
) -> Path:
    """Grouped bars: per method, the fraction of first subgoals that move k cubes."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    width = 0.8 / max(1, len(histograms))
    longest = max((len(h) for h in histograms.values()), default=0)
    for i, (label, counts) in enumerate(histograms.items()):
        total = max(1, sum(counts))
        shares = [c / total for c in counts] + [0.0] * (longest - len(counts))
        positions = np.arange(longest) + (i - (len(histograms) - 1) / 2) * width
        ax.bar(positions, shares, width=width, color=f"C{i % 10}", label=f"{label} (mean {means[label]:.2f})")
    ax.set_xticks(range(longest))
    ax.set_xlabel("cubes modified by the first subgoal")
    ax.set_ylabel("share of subgoals")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    return _save(fig, path)
