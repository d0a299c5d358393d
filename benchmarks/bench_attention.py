"""Why EntityAttention and hecrl_agents.malloc look the way they do: the measurements behind them.

1. Attention over 4 entities (EIT, batch 512): the fused kernel vs elementwise products and a head-sum
   matmul (what EntityAttention does for small sets).
2. Self-attention over 12 tokens (the Subgoal Diffuser, batch 256 as at sampling and 512 as in training):
   the fused kernel per sample vs 4 samples packed into one sequence with a block-diagonal mask.
3. One EIT value forward + backward at batch 512 in a fresh process, with and without the malloc
   tuning (separate processes: the thresholds are process-wide).

    uv run python benchmarks/bench_attention.py     # records the run (benchmarks/report.py)
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import torch
from report import append_section, machine_info  # benchmarks/report.py

from hecrl_agents import eit


def timed(fn, reps: int = 20) -> float:
    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1e3


def attention_ms(batch: int, tokens: int, small: int, pack: int, backward: bool) -> float:
    attn = eit.EntityAttention(64, 8)
    x = torch.randn(batch, tokens, 64, requires_grad=backward)
    old = eit.SMALL_ATTENTION, eit.PACK
    eit.SMALL_ATTENTION, eit.PACK = small, pack
    try:
        if backward:
            return timed(lambda: attn(x, x).sum().backward())
        with torch.no_grad():
            return timed(lambda: attn(x, x))
    finally:
        eit.SMALL_ATTENTION, eit.PACK = old


def child() -> None:
    """Print the ms of one EIT V forward + backward at batch 512 (run in a fresh process)."""
    from hecrl_agents.malloc import tune_malloc

    if os.environ.get("TUNE") == "1":
        tune_malloc()
    value = eit.EITValue(13, eit.EITConfig())
    s, g = torch.randn(512, 4, 13), torch.randn(512, 4, 13)
    print(timed(lambda: value(s, g).sum().backward(), reps=10))


def main() -> None:
    if sys.argv[1:] == ["--child"]:
        child()
        return
    rows = ["| case | baseline | ms | ours | ms | speed-up |", "|---|---|---|---|---|---|"]
    for backward in (False, True):
        kind = "fwd+bwd" if backward else "fwd"
        fused = attention_ms(512, 4, 0, 1, backward)
        small = attention_ms(512, 4, 64, 1, backward)
        rows.append(
            f"| 4 entities, batch 512, {kind} | fused kernel | {fused:.2f} | elementwise + head-sum matmul "
            f"| {small:.2f} | {fused / small:.2f}x |"
        )
        for batch in (256, 512):
            plain = attention_ms(batch, 12, 0, 1, backward)
            packed = attention_ms(batch, 12, 0, 4, backward)
            rows.append(
                f"| 12 tokens, batch {batch}, {kind} | fused kernel | {plain:.2f} | 4 samples packed "
                f"| {packed:.2f} | {plain / packed:.2f}x |"
            )
    ms = {}
    for tune in ("0", "1"):
        env = {**os.environ, "TUNE": tune, "HECRL_NO_MALLOC_TUNING": ""}
        out = subprocess.run([sys.executable, __file__, "--child"], env=env, capture_output=True, text=True)
        ms[tune] = float(out.stdout.strip().splitlines()[-1])
    rows.append(
        f"| EIT V fwd+bwd, batch 512 (fresh process) | default glibc malloc | {ms['0']:.1f} | "
        f"tune_malloc() | {ms['1']:.1f} | {ms['0'] / ms['1']:.2f}x |"
    )
    table = "\n".join(rows)
    print(table)
    extra = (f"float32, d = 64, 8 heads; {torch.get_num_threads()} torch threads",)
    append_section("bench_attention.py", machine_info(("torch",)), table, extra)


if __name__ == "__main__":
    main()
