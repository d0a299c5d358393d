"""torch.compile of the agents' loss functions, with a fallback to eager and the rule for when to use it.

Every agent keeps its losses as pure functions of tensors (``agent.losses``: no optimiser step, no random
draws inside), so the whole forward pass of one loss, and through AOTAutograd its backward, is one
compiled graph: inductor fuses the elementwise chains (small-set attention, AdaLN modulation, GELU,
LayerNorm, dtype casts) that dominate these small networks. The optimiser steps, gradient clipping and
Polyak / EMA updates stay eager (fused Adam, foreach ops). Checkpoints are unchanged: nothing is
wrapped or renamed in the modules.

Compiling costs minutes on a 2-core CPU before the first update, so ``TrainConfig.compile="auto"``
compiles only runs long enough to win it back (``AUTO_MIN_UPDATES``; benchmarks/bench_compile.py
measures the time to the first update and the break-even count). If compiling or running the
compiled code fails, that loss runs eagerly from then on, after a warning that names the cause.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
from torch.utils._pytree import tree_map

COMPILE_CHOICES = ("auto", "on", "off")
LEGACY = {"true": "on", "false": "off"}  # configs saved when ``compile`` was a bool
# "auto" compiles runs of at least this many (remaining) updates. benchmarks/bench_compile.py measured
# the break-even with a cold compile cache at 2,106 updates (EC-IQL, bfloat16, 2 threads, an AMX CPU) and
# at 807 / 1,192 (EC-SGIQL / EC-IQL, float32, 1 thread as in a sweep job, beside two training jobs, a CPU
# without native bfloat16; docs/benchmarks.md); with a warm cache (a sweep's next job) it is under 100.
# 3,000 clears every cold figure; shorter runs (smoke runs, tests) stay eager. It was 10,000, which left
# a 10,000-update ladder run resumed at 6,000 eager at 1.34x the compiled time per update.
AUTO_MIN_UPDATES = 3_000
# ... and only the agents whose compiled update measured faster (bench_ec_agents.py: the EIT agents'
# elementwise chains fuse); the flat MLP agents' updates are matmul-bound and compiled no faster
# (bench_agents.py), and EC-Diffuser's compiled update is unmeasured.
AUTO_AGENTS = ("ec-iql", "ec-sgiql")


def should_compile(choice: str, updates: int, agent: str | None = None) -> bool:
    """Whether a run of ``agent`` with ``updates`` remaining updates compiles under ``compile=choice``
    (``agent`` None: any agent that auto compiles)."""
    choice = LEGACY.get(str(choice).lower(), choice)
    if choice not in COMPILE_CHOICES:
        raise ValueError(f"compile={choice!r}: expected one of {COMPILE_CHOICES}")
    if choice == "auto":
        return updates >= AUTO_MIN_UPDATES and (agent is None or agent in AUTO_AGENTS)
    return choice == "on"


class CompiledFunction:
    """One pure function (a loss, a network call) under torch.compile. On any failure of the compiled
    call it reruns the plain function (a genuine error raises from there, as without compiling), warns
    once with the cause and stays eager."""

    def __init__(self, name: str, fn: Callable, **compile_options):
        self.name = name
        self.fn = fn
        self.compiled = torch.compile(fn, **compile_options)
        # CUDA graphs reuse their output memory at the next replay: outputs read later (the metrics, at
        # the end of an update) are copied out
        self.clone_outputs = compile_options.get("mode") == "reduce-overhead"
        self.failure: Exception | None = None

    def __call__(self, *args):
        if self.failure is not None:
            return self.fn(*args)
        try:
            out = self.compiled(*args)
            return tree_map(torch.clone, out) if self.clone_outputs else out
        except Exception as error:  # compiler or backend errors of any kind; checked by the eager rerun
            result = self.fn(*args)
            self.failure = error
            warnings.warn(
                f"torch.compile failed for the {self.name} ({describe(error)}); "
                "running it eagerly from now on (hecrl-train --compile off skips compiling)",
                RuntimeWarning,
                stacklevel=3,
            )
            return result


def describe(error: BaseException) -> str:
    """The failure and its root cause in one line, e.g. "BackendCompilerFailed <- CalledProcessError: ..."."""
    chain = [error]
    while len(chain) < 10:
        inner = getattr(chain[-1], "inner_exception", None) or chain[-1].__cause__
        if inner is None or inner in chain:
            break
        chain.append(inner)
    root = chain[-1]
    message = " ".join(str(root).split())[:300]
    names = " <- ".join(type(e).__name__ for e in chain)
    return f"{names}: {message}" if message else names


def compile_agent(agent, mode: str | None = None, backend: str = "inductor") -> None:
    """Compile every loss of ``agent`` and, for EC-SGIQL, the two networks of subgoal selection (lazily:
    the work happens at each function's first call).

    ``mode``: torch.compile's mode; None picks "reduce-overhead" (CUDA graphs) for the losses on CUDA and
    the default on CPU. ``backend``: "inductor", or e.g. "aot_eager" (traces and partitions the graphs
    without generating code: the tests).
    """
    uncompile_agent(agent)
    device = next(agent.parameters()).device
    if mode is None and device.type == "cuda":
        mode = "reduce-overhead"
    options = {"backend": backend, "dynamic": False, **({"mode": mode} if mode else {})}
    losses = agent.losses
    agent._compiled_losses = {k: CompiledFunction(f"{k} loss", fn, **options) for k, fn in losses.items()}
    sampling = getattr(agent, "sampling", None)
    if sampling is not None:
        # the batch of candidates (rows x N) changes with the envs being refreshed: dynamic shapes after
        # the first change; no CUDA graphs (one graph per shape would be recorded)
        options = {"backend": backend, "dynamic": None}
        agent._compiled_sampling = {k: CompiledFunction(k, fn, **options) for k, fn in sampling.items()}


def uncompile_agent(agent) -> None:
    """Back to the plain functions."""
    agent.__dict__.pop("_compiled_losses", None)
    agent.__dict__.pop("_compiled_sampling", None)
