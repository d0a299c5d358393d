"""Image encoders: encode time per image and training-step time, fp32 against bf16 autocast.

The paper's configurations (spec encoders.md 5.1 and 2.1): VQ-VAE 17,008,211 parameters, 128 x 128
views; DLP with K = 20 particles per view. Encoding goes through ``FrozenEncoder`` (the code path of
``hecrl-train encode`` and of online encoding at evaluation); a training step is forward, backward and
Adam on a batch of random images. Each row is compared with the reference implementation's figures on
this 2-core CPU as quoted in the issue / spec 7.4 (fp32, 2 threads; quoted, not measured here):
VQ-VAE encode 190 ms per image at batch 32; DLP encode 250 ms per image at batch 32 and about 1300 ms
at batch 1; DLP training step 60 s at batch 32.

    uv run python benchmarks/bench_encoders.py                 # records the run (benchmarks/report.py)
    uv run python benchmarks/bench_encoders.py --quick         # one repetition, prints only
    uv run python benchmarks/bench_encoders.py --device cuda   # images per second on a GPU
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from report import append_section, machine_info  # benchmarks/report.py

from hecrl_agents.encoders.base import FrozenEncoder, autocast, make_encoder
from hecrl_agents.malloc import tune_malloc

REFERENCE_MS = {
    "vqvae encode 32": 190.0,
    "dlp encode 32": 250.0,
    "dlp encode 1": 1300.0,
    "dlp train 32": 60_000,
}


def timed(fn, reps: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    sync()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    sync()
    return (time.perf_counter() - t0) / reps


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def images(n: int, size: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def encode_row(model, batch: int, precision: str, channels_last: bool, reps: int, device: str) -> float:
    """Milliseconds per image of FrozenEncoder.encode_images at this batch size."""
    encoder = FrozenEncoder(model, device, precision, channels_last=channels_last, batch_size=batch)
    frames = images(batch, encoder.image_size)
    return 1000 * timed(lambda: encoder.encode_images(frames), reps) / batch


def train_row(
    kind: str, config: dict, batch: int, precision: str, reps: int, device: str, micro: int | None = None
) -> float:
    """Milliseconds per training step (forward, backward, Adam) at this batch size, with gradients
    accumulated over parts of ``micro`` images as hecrl-train encoder does (None: the whole batch)."""
    torch.manual_seed(0)
    model = make_encoder(kind, config).to(device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-4, eps=1e-4)
    x = torch.rand(batch, 3, model.config.image_size, model.config.image_size, device=device)
    generator = torch.Generator(device=device).manual_seed(0)
    extra = {"generator": generator} if kind == "dlp" else {}

    def step():
        optimizer.zero_grad(set_to_none=True)
        for part in torch.split(x, micro or batch):
            with autocast(precision, device):
                loss, _ = model.loss(part, **extra)
            (loss * (len(part) / batch)).backward()
        optimizer.step()

    return 1000 * timed(step, reps)


def has_dlp() -> bool:
    try:
        import hecrl_agents.encoders.dlp  # noqa: F401
    except ImportError:
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="one repetition; print only")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--note", default=None, help="a line added to the report (e.g. 'machine shared')")
    args = parser.parse_args()
    tune_malloc()
    reps = 1 if args.quick else 3
    device, batch = args.device, args.batch
    rows = []  # (model, workload, settings, ms, reference key)
    torch.manual_seed(0)
    vq = make_encoder("vqvae", {})
    for precision, cl in (("fp32", False), ("fp32", True), ("bf16", False), ("bf16", True)):
        ms = encode_row(vq, batch, precision, cl, reps, device)
        rows.append(
            (
                "VQ-VAE",
                f"encode, batch {batch}",
                f"{precision}{' channels-last' if cl else ''}",
                ms,
                "vqvae encode 32",
            )
        )
        print(rows[-1], flush=True)
    micro = 8 if device == "cpu" else None  # hecrl-train encoder's default micro_batch
    vq_rows = [("fp32", None), ("bf16", None)] + ([("fp32", micro), ("bf16", micro)] if micro else [])
    for precision, parts in vq_rows:
        ms = train_row("vqvae", {}, batch, precision, max(1, reps - 1), device, parts) / batch
        label = f"{precision}{f', micro-batch {parts}' if parts else ''}"
        rows.append(("VQ-VAE", f"training step, batch {batch} (per image)", label, ms, None))
        print(rows[-1], flush=True)
    if has_dlp():
        dlp_precision = {"fp32": "float32", "bf16": "bfloat16"}
        for precision in ("fp32", "bf16"):
            torch.manual_seed(0)
            dlp = make_encoder("dlp", {"num_particles": 20, "precision": dlp_precision[precision]})
            for b in (batch, 1):
                ms = encode_row(dlp, b, "fp32", False, reps if b > 1 else 3 * reps, device)
                rows.append(
                    (
                        "DLP K=20",
                        f"encode, batch {b}",
                        f"dlp.precision={precision}",
                        ms,
                        f"dlp encode {1 if b == 1 else 32}",
                    )
                )
                print(rows[-1], flush=True)
        for precision, parts in [("fp32", None), ("bf16", None)] + ([("fp32", micro)] if micro else []):
            config = {"num_particles": 20, "precision": dlp_precision[precision]}
            ms = train_row("dlp", config, batch, "fp32", max(1, reps - 1), device, parts)
            rows.append(
                (
                    "DLP K=20",
                    f"training step, batch {batch}",
                    f"dlp.precision={precision}{f', micro-batch {parts}' if parts else ''}",
                    ms,
                    "dlp train 32",
                )
            )
            print(rows[-1], flush=True)
    lines = [
        "| model | workload | settings | ms | images/s | reference ms | speed-up |",
        "|---|---|---|---|---|---|---|",
    ]
    for model, workload, settings, ms, ref in rows:
        per_image = (
            ms / batch if workload.startswith("training step, batch") and "per image" not in workload else ms
        )
        rate = 1000 / per_image
        reference = REFERENCE_MS.get(ref) if batch == 32 or ref == "dlp encode 1" else None
        ref_text = f"{reference:.0f}" if reference else "-"
        speed = f"{reference / ms:.1f}x" if reference else "-"
        lines.append(f"| {model} | {workload} | {settings} | {ms:.1f} | {rate:.1f} | {ref_text} | {speed} |")
    table = "\n".join(lines)
    print(table)
    if not args.quick:
        info = machine_info(("torch",))
        extra = (
            f"device: {device}; torch threads: {torch.get_num_threads()}; {reps} repetitions after 1 warm-up",
            "ms: per image for encode rows and 'per image' rows, per step for the DLP training rows",
            "reference: the issue's / spec 7.4's figures for the reference code on this CPU (quoted)",
        ) + ((args.note,) if args.note else ())
        append_section("bench_encoders.py", info, table, extra)


if __name__ == "__main__":
    main()
