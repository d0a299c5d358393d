"""Value-based subgoal selection (the paper's Algorithm 1) and the Chamfer loss of the AWR ablation.

Algorithm 1, for each row (one env) with N candidates g~_i from the diffuser:

    v_i = V(g~_i, g)        how close the candidate is to the goal
    r_i = V(s, g~_i)        how reachable it is from the current state
    filter:   v_i <- -inf  where r_i < R        (keep the reachable ones: r_i >= R)
    choose:   i* = argmax_i v_i                  (the first index on ties)
    fallback: subgoal = g  where V(s, g) > v_i*  (also when nothing survived the filter: v_i* = -inf)

These are the reference code's tie rules; ``strict_ties=True`` gives the paper's (keep r_i > R, fall
back when v_i* <= V(s, g)). They differ only on exact ties. Without the filter (the Max Value and
Random Sample ablations) there is no fallback either: the argmax candidate is always used.
"""

from __future__ import annotations

import torch


def select_subgoals(
    candidates: torch.Tensor,
    goal: torch.Tensor,
    goal_values: torch.Tensor,
    reach_values: torch.Tensor,
    direct_values: torch.Tensor,
    threshold: float,
    use_filter: bool = True,
    strict_ties: bool = False,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Pick one subgoal per row.

    candidates (R, N, ...), goal (R, ...), goal_values v and reach_values r (R, N), direct_values
    V(s, g) (R,). Returns the subgoals (R, ...) and a dict with ``index`` (R,) of the chosen candidate,
    ``fallback`` (R,) bool (the goal was used) and ``kept`` (R,) the candidates that passed the filter.
    """
    if candidates.ndim < 2 or candidates.shape[:2] != goal_values.shape:
        raise ValueError(
            f"candidates {tuple(candidates.shape)} must be (R, N, ...) matching the values "
            f"{tuple(goal_values.shape)}"
        )
    if reach_values.shape != goal_values.shape or direct_values.shape != goal_values.shape[:1]:
        raise ValueError(
            f"reach_values {tuple(reach_values.shape)} / direct_values {tuple(direct_values.shape)} do not "
            f"match goal_values {tuple(goal_values.shape)}"
        )
    rows = torch.arange(len(candidates), device=candidates.device)
    scores = goal_values
    if use_filter:
        keep = reach_values > threshold if strict_ties else reach_values >= threshold
        scores = torch.where(keep, goal_values, torch.full_like(goal_values, -torch.inf))
    else:
        keep = torch.ones_like(goal_values, dtype=torch.bool)
    index = torch.argmax(scores, dim=1)  # the first maximum on ties
    best = scores[rows, index]
    chosen = candidates[rows, index]
    if use_filter:
        fallback = best <= direct_values if strict_ties else direct_values > best
        chosen = torch.where(fallback.view(-1, *[1] * (chosen.ndim - 1)), goal, chosen)
    else:
        fallback = torch.zeros_like(index, dtype=torch.bool)
    return chosen, {"index": index, "fallback": fallback, "kept": keep.sum(dim=1)}


def chamfer_distance(pred: torch.Tensor, target: torch.Tensor, views: int = 1) -> torch.Tensor:
    """Per-sample Chamfer distance between particle sets (B, M, F), L1 cost, both directions averaged,
    computed within each view separately (M / views consecutive particles per view); shape (B,)."""
    if pred.shape != target.shape or pred.ndim != 3:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} must be equal (B, M, F)")
    b, m, f = pred.shape
    if m % views:
        raise ValueError(f"{m} particles do not split into {views} equal views")
    p = pred.reshape(b * views, m // views, f)
    q = target.reshape(b * views, m // views, f)
    cost = torch.cdist(p, q, p=1)  # (B*V, i over pred, j over target)
    to_target = cost.min(dim=1).values  # each target's nearest prediction
    to_pred = cost.min(dim=2).values  # each prediction's nearest target
    return ((to_target + to_pred) / 2).reshape(b, m).mean(dim=1)
