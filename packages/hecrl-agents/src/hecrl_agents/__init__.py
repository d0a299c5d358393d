"""Offline goal-conditioned RL agents of the HECRL suite (GCIQL, HIQL)."""

# torch's optimisers import torch._dynamo (and with it triton) lazily, on first use. If that first
# happens after Mesa's EGL driver is loaded (any rendered MuJoCo frame), the process crashes: import it
# now, while it is safe.
import torch._dynamo  # noqa: F401
