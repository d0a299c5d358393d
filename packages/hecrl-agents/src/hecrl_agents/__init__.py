"""Offline goal-conditioned RL agents of the HECRL suite (GCIQL, HIQL)."""

# torch's optimisers import torch._dynamo, and with it triton (CUDA wheels), lazily, on first use. If
# triton's LLVM is loaded after Mesa's EGL driver (any rendered MuJoCo frame), the process crashes
# (segfault). Loading triton now is enough, and costs about 0.5 s where torch._dynamo costs several:
# tests/test_import_order.py checks both (no crash, no torch._dynamo at import).
try:
    import triton  # noqa: F401
except ImportError:  # CPU-only torch wheels have no triton, and nothing to crash
    pass
