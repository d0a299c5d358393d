"""Aggregates over seeds: mean ± std as the paper reports, stratified-bootstrap intervals, and the
updates a method needs to reach a success threshold.

The interval is rliable's (Agarwal et al., 2021): resample the runs of each task with replacement,
independently per task (stratified), recompute the aggregate, and take the 2.5 and 97.5 percentiles
of the replicates. It is written out here rather than imported: rliable 1.2.0 (an sdist) needs
arch < 8, whose import fails with the pandas 3 that resolves beside our numpy and scipy pins, and it
pulls in arch, statsmodels, pandas and seaborn (11 packages) for this one resampling loop; its interval
on a test case is checked in tests/test_experiments.py. With one task it is the ordinary percentile
bootstrap of the mean over seeds; with one seed it collapses to the value itself.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

REPLICATES = 2000
LEVEL = 0.95


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and (population, ddof = 0) standard deviation over seeds."""
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0:
        raise ValueError("mean_std of no values")
    return float(array.mean()), float(array.std())


def mean_of_task_means(tasks: Sequence[np.ndarray]) -> float:
    return float(np.mean([np.mean(t) for t in tasks]))


def stratified_bootstrap(
    tasks: Sequence[Sequence[float]],
    aggregate: Callable[[list[np.ndarray]], float] = mean_of_task_means,
    replicates: int = REPLICATES,
    level: float = LEVEL,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile interval of ``aggregate`` over tasks, resampling each task's runs on their own."""
    tasks = [np.asarray(t, dtype=np.float64) for t in tasks]
    if not tasks or any(t.size == 0 for t in tasks):
        raise ValueError("stratified_bootstrap needs at least one run per task")
    rng = np.random.default_rng(seed)
    draws = np.empty(replicates)
    for r in range(replicates):
        draws[r] = aggregate([t[rng.integers(0, t.size, t.size)] for t in tasks])
    tail = (1.0 - level) / 2 * 100
    low, high = np.percentile(draws, [tail, 100 - tail])
    return float(low), float(high)


def seeds_text(n: int) -> str:
    """A seed count for tables and legends: "1 seed", "3 seeds"."""
    return "1 seed" if n == 1 else f"{n} seeds"


@dataclass
class Aggregate:
    """One table cell: seeds' values summarised."""

    mean: float
    std: float
    low: float
    high: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float], seed: int = 0) -> Aggregate:
        mean, std = mean_std(values)
        low, high = stratified_bootstrap([values], seed=seed)
        return cls(mean, std, low, high, len(values))

    def scaled(self, factor: float) -> Aggregate:
        return Aggregate(self.mean * factor, self.std * factor, self.low * factor, self.high * factor, self.n)

    def text(self, digits: int = 1, interval: bool = True) -> str:
        cell = f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"
        return f"{cell} [{self.low:.{digits}f}, {self.high:.{digits}f}]" if interval and self.n > 1 else cell

    def seeds(self) -> str:
        """How many seeds the cell summarises: "1 seed", "3 seeds"."""
        return seeds_text(self.n)


def common_steps(curves: Sequence[dict[int, float]]) -> list[int]:
    """Update counts at which every seed was evaluated."""
    steps = set(curves[0])
    for curve in curves[1:]:
        steps &= set(curve)
    return sorted(steps)


def first_crossing(steps: Sequence[int], values: Sequence[float], threshold: float) -> int | None:
    for step, value in zip(steps, values, strict=True):
        if value >= threshold:
            return int(step)
    return None


@dataclass
class Threshold:
    """Updates until the mean over seeds first reaches ``threshold``, with a bootstrap interval."""

    threshold: float
    updates: int | None
    """First update count with mean success >= threshold; None if never within the budget."""
    low: int | None
    high: int | None
    reached_fraction: float
    """Fraction of bootstrap replicates whose mean curve reaches the threshold."""
    peak: float
    peak_updates: int
    budget: int

    def text(self) -> str:
        if self.updates is None:
            return f"not reached by {self.budget:,} (peak {self.peak * 100:.0f}% at {self.peak_updates:,})"
        interval = ""
        if self.low is not None:
            interval = f" [{self.low:,}, {self.high:,}]"
            if self.reached_fraction < 1:
                interval += f" ({self.reached_fraction:.0%} of resamples reach it)"
        return f"{self.updates:,}{interval}"


def updates_to_threshold(
    curves: Sequence[dict[int, float]],
    threshold: float = 0.5,
    replicates: int = REPLICATES,
    level: float = LEVEL,
    seed: int = 0,
) -> Threshold:
    """The first update count at which the seeds' mean curve reaches ``threshold``.

    ``curves``: one {updates: value} per seed. The interval resamples seeds (bootstrap), recomputes
    the mean curve and its first crossing; replicates that never cross are counted in
    ``reached_fraction`` and left out of the percentiles."""
    steps = common_steps(curves)
    if not steps:
        raise ValueError("the seeds share no evaluation step")
    matrix = np.array([[curve[s] for s in steps] for curve in curves])
    mean = matrix.mean(axis=0)
    peak = int(np.argmax(mean))
    point = first_crossing(steps, mean, threshold)
    rng = np.random.default_rng(seed)
    crossings = []
    for _ in range(replicates):
        sample = matrix[rng.integers(0, len(matrix), len(matrix))].mean(axis=0)
        crossings.append(first_crossing(steps, sample, threshold))
    reached = [c for c in crossings if c is not None]
    low = high = None
    if reached and len(curves) > 1:
        tail = (1.0 - level) / 2 * 100
        low, high = (int(v) for v in np.percentile(reached, [tail, 100 - tail], method="nearest"))
    return Threshold(
        threshold,
        point,
        low,
        high,
        len(reached) / replicates,
        float(mean[peak]),
        int(steps[peak]),
        int(steps[-1]),
    )
