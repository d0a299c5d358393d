"""Which matmul precision the agents run in.

``"auto"`` (the default) picks bfloat16 autocast only where the hardware computes bfloat16 natively:
CUDA devices that support it, and CPUs with AMX or AVX512-BF16. Elsewhere bfloat16 is emulated and
slower than float32, not faster: on a 2-core AVX-512 Xeon without AMX a GCIQL update took 2.6x as long
in bfloat16 as in float32 and an EC-IQL update 2.0x (2026-12-16, bench_agents.py / bench_ec_agents.py
--quick, 2 threads); where AMX is present the same GCIQL update is about 1.5x faster in bfloat16
(docs/benchmarks.md). So a fixed bfloat16 default made every run on such a CPU 2-2.6x slower.
"""

from __future__ import annotations

import functools

import torch

PRECISIONS = ("auto", "bfloat16", "float32")


@functools.cache
def native_bfloat16(device_type: str) -> bool:
    """Whether ``device_type`` ("cpu", "cuda") computes bfloat16 matmuls in hardware."""
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device_type != "cpu":
        return False
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # private, hence the guard
    try:
        return any(getattr(torch.cpu, name)() for name in checks if hasattr(torch.cpu, name))
    except RuntimeError:
        return False


def resolve_precision(precision: str, device: torch.device | str) -> str:
    """``"bfloat16"`` or ``"float32"`` for a configured ``precision`` ("auto", "bfloat16", "float32")."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r}: expected one of {PRECISIONS}")
    if precision != "auto":
        return precision
    return "bfloat16" if native_bfloat16(torch.device(device).type) else "float32"
