"""Every agent and both image encoders on a GPU: finite losses, updates per second, peak memory.

A few hundred updates of GCIQL, HIQL, EC-IQL, EC-SGIQL (batch 512) and EC-Diffuser (batch 64) at the
paper's network sizes on random PPP-Cube-3 state batches, eager and compiled (hecrl_agents.compiled:
torch.compile of every loss, CUDA graphs through mode "reduce-overhead" on CUDA), EC-SGIQL's subgoal
selection (N = 256), and training steps of the two image encoders (VQ-VAE and DLP, batch 32, bf16
autocast). Each row checks that every loss stayed finite.

    uv run python benchmarks/bench_gpu.py                         # CUDA; appends to docs/benchmarks.md
    uv run python benchmarks/bench_gpu.py --device cpu --steps 3  # the same code path on the CPU (smoke)

Without CUDA and without ``--device cpu`` it prints why it skipped and exits 0. On the CPU the compiled
rows are left out unless ``--compile on`` (compiling takes minutes there; bench_compile.py measures it).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import torch
from bench_agents import ACTIONS, SHAPE, batch  # random PPP-Cube-3 state batches
from report import append_section, machine_info  # benchmarks/report.py

from hecrl_agents.compiled import compile_agent
from hecrl_agents.diffusion import DiffuserConfig
from hecrl_agents.ec_agents import ECIQL, ECSGIQL, SGIQLConfig
from hecrl_agents.ec_diffuser import ECDiffuser, ECDiffuserConfig
from hecrl_agents.eit import EITConfig
from hecrl_agents.encoders.base import autocast, make_encoder
from hecrl_agents.iql import GCIQL, HIQL, IQLConfig
from hecrl_agents.malloc import tune_malloc
from hecrl_agents.normalizer import ObsNormalizer

AGENTS = ("gciql", "hiql", "ec-iql", "ec-sgiql", "ec-diffuser")
SMALL_ENCODERS = {  # --small: the same code on tiny images and networks
    "vqvae": {"image_size": 32, "base_channels": 16, "channel_mult": [1, 2], "z_channels": 16, "groups": 8},
    "dlp": {"image_size": 64, "num_particles": 4, "glimpse_size": 16},
}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_mib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def make_agent(name: str, small: bool):
    """An agent at the paper's sizes (``small``: tiny networks, for the CPU smoke test)."""
    normalizer = ObsNormalizer(np.zeros(SHAPE[-1]), np.ones(SHAPE[-1]))
    iql = IQLConfig(hidden_dim=32, num_layers=2) if small else IQLConfig()
    eit = EITConfig(embed_dim=16, heads=4, hidden_dim=32) if small else EITConfig()
    if name == "gciql":
        return GCIQL(SHAPE, ACTIONS, normalizer, iql)
    if name == "hiql":
        return HIQL(SHAPE, ACTIONS, normalizer, iql)
    if name == "ec-iql":
        return ECIQL(SHAPE, ACTIONS, normalizer, iql, eit=eit)
    if name == "ec-sgiql":
        diffuser = (
            DiffuserConfig(embed_dim=16, heads=4, layers=2, hidden_dim=32) if small else DiffuserConfig()
        )
        return ECSGIQL(SHAPE, ACTIONS, normalizer, iql, eit=eit, sgiql=SGIQLConfig(diffuser=diffuser))
    f = SHAPE[-1]
    stats = {
        "obs_min": -np.ones(f),
        "obs_max": np.ones(f),
        "action_min": -np.ones(5),
        "action_max": np.ones(5),
    }
    config = ECDiffuserConfig(embed_dim=16, hidden_dim=32, layers=2, heads=4) if small else ECDiffuserConfig()
    return ECDiffuser(SHAPE, ACTIONS, stats, config)


def window_batch(rng: np.random.Generator, size: int, horizon: int) -> dict:
    return {
        "observations": rng.uniform(-1, 1, (size, horizon, *SHAPE)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (size, horizon, ACTIONS)).astype(np.float32),
    }


def run_agent(name: str, compiled: bool, steps: int, device: torch.device, small: bool, batch_size: int):
    """(first update s, updates/s over the rest, peak MiB, all losses finite)."""
    agent = make_agent(name, small).to(device)
    if compiled:
        compile_agent(agent)
    rng = np.random.default_rng(0)
    if name == "ec-diffuser":
        size = max(1, batch_size // 8)  # the presets' 64 for 512
        batches = [window_batch(rng, size, agent.config.horizon) for _ in range(4)]
    else:
        batches = [batch(rng, batch_size) for _ in range(4)]
    reset_peak(device)
    finite = True
    t0 = time.perf_counter()
    metrics = agent.update(batches[0])
    sync(device)
    first = time.perf_counter() - t0
    finite &= all(math.isfinite(v) for v in metrics.values())
    t0 = time.perf_counter()
    for i in range(1, steps):
        metrics = agent.update(batches[i % len(batches)])
        finite &= all(math.isfinite(v) for v in metrics.values())  # a host sync per update, as in training
    sync(device)
    rate = (steps - 1) / (time.perf_counter() - t0) if steps > 1 else float("nan")
    return first, rate, peak_mib(device), finite, agent


def run_selection(agent, steps: int, device: torch.device):
    """(first call s, selections/s, peak MiB, finite) of N = 256 candidates for one env."""
    agent.sgiql.num_samples = 256
    obs = np.random.default_rng(1).normal(size=(1, *SHAPE)).astype(np.float32)
    s = agent.prepare(obs)
    reset_peak(device)
    t0 = time.perf_counter()
    chosen, info = agent.propose_subgoals(s, s)
    sync(device)
    first = time.perf_counter() - t0
    finite = bool(torch.isfinite(chosen).all())
    t0 = time.perf_counter()
    for _ in range(max(1, steps // 10)):
        chosen, info = agent.propose_subgoals(s, s)
        finite &= bool(torch.isfinite(chosen).all())
    sync(device)
    return first, max(1, steps // 10) / (time.perf_counter() - t0), peak_mib(device), finite


def run_encoder(kind: str, steps: int, device: torch.device, small: bool, batch_size: int):
    """(first step s, steps/s, peak MiB, finite) of encoder training steps (Adam, bf16 autocast)."""
    torch.manual_seed(0)
    if small:
        config = SMALL_ENCODERS[kind]
    else:
        config = {"num_particles": 20} if kind == "dlp" else {}
    model = make_encoder(kind, config).to(device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-4, eps=1e-4)
    size = model.config.image_size
    x = torch.rand(batch_size, 3, size, size, device=device)
    extra = {"generator": torch.Generator(device=device).manual_seed(0)} if kind == "dlp" else {}

    def step() -> bool:
        optimizer.zero_grad(set_to_none=True)
        with autocast("bf16", device):
            loss, _ = model.loss(x, **extra)
        loss.backward()
        optimizer.step()
        return bool(torch.isfinite(loss.detach()))

    reset_peak(device)
    t0 = time.perf_counter()
    finite = step()
    sync(device)
    first = time.perf_counter() - t0
    n = max(1, steps // 10) if not small else 1
    t0 = time.perf_counter()
    for _ in range(n):
        finite &= step()
    sync(device)
    return first, n / (time.perf_counter() - t0), peak_mib(device), finite


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--device", default="cuda", help="cuda (default) or cpu (a smoke run of the same path)"
    )
    parser.add_argument("--steps", type=int, default=300, help="updates per agent row (encoders: a tenth)")
    parser.add_argument("--compile", choices=("auto", "on", "off"), default="auto", help="auto: on for CUDA")
    parser.add_argument("--small", action="store_true", help="tiny networks and batches (the test suite)")
    parser.add_argument("--no-report", action="store_true", help="print only")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(
            f"bench_gpu.py: skipped, CUDA is not available here (torch {torch.__version__}, "
            f"CUDA build {torch.version.cuda}); run it on a GPU machine, or pass --device cpu for a smoke run"
        )
        return 0
    device = torch.device(args.device)
    if device.type == "cpu":
        tune_malloc()
    modes = {"auto": (False, True) if device.type == "cuda" else (False,), "on": (True,), "off": (False,)}
    batch_size = 16 if args.small else 512
    rows = []  # (workload, mode, first s, per second, peak MiB, finite)
    for name in AGENTS:
        for compiled in modes[args.compile]:
            first, rate, peak, finite, agent = run_agent(
                name, compiled, args.steps, device, args.small, batch_size
            )
            mode = "compiled" if compiled else "eager"
            rows.append((f"{name} update", mode, first, rate, peak, finite))
            print(rows[-1], flush=True)
            if name == "ec-sgiql":
                rows.append(
                    ("ec-sgiql subgoal selection N=256", mode, *run_selection(agent, args.steps, device))
                )
                print(rows[-1], flush=True)
            del agent
    encoder_batch = 2 if args.small else 32
    for kind in ("vqvae", "dlp"):
        rows.append(
            (
                f"{kind} training step",
                "eager",
                *run_encoder(kind, args.steps, device, args.small, encoder_batch),
            )
        )
        print(rows[-1], flush=True)
    lines = [
        "| workload | mode | first call s | per second | ms each | peak memory MiB | losses finite |",
        "|---|---|---|---|---|---|---|",
    ]
    for workload, mode, first, rate, peak, finite in rows:
        peak_text = f"{peak:.0f}" if peak is not None else "-"
        lines.append(
            f"| {workload} | {mode} | {first:.2f} | {rate:.1f} | {1000 / rate:.1f} | {peak_text} | "
            f"{'yes' if finite else 'NO'} |"
        )
    table = "\n".join(lines)
    print(table)
    if not all(row[-1] for row in rows):
        print("bench_gpu.py: some losses were not finite", file=sys.stderr)
        return 1
    if not args.no_report and not args.small:
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
        extra = (
            f"device: {name}; agents at the paper's sizes, batch {batch_size} "
            f"(EC-Diffuser {batch_size // 8}); "
            f"{args.steps} updates per row (selection and encoders: {max(1, args.steps // 10)}); "
            f"encoders batch {encoder_batch}, bf16 autocast",
            "compiled: hecrl_agents.compiled.compile_agent (torch.compile of every loss; reduce-overhead = "
            "CUDA graphs on CUDA); first call includes compiling",
        )
        append_section("bench_gpu.py", machine_info(("torch",)), table, extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
