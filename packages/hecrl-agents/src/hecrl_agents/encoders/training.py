"""``hecrl-train encoder``: train a DLP or VQ-VAE on a pixel dataset, resumably.

The run directory holds ``config.json``, ``checkpoints/{latest,best}.pt`` (best = lowest validation
loss), ``losses.csv`` and ``tensorboard/`` (every loss term), and ``images/step_<n>.png``
(input | reconstruction | particle positions). Running the same command again resumes from
``latest.pt``: model, optimiser, step, image-stream position and the torch random state, so the
resumed run makes the same updates as an uninterrupted one. SIGTERM or Ctrl-C stops it after the update
in progress with ``latest.pt`` and a reconstruction PNG written there.

Randomness: the model is initialised inside ``torch.random.fork_rng`` seeded from the config, DLP's
sampling noise comes from an explicit ``torch.Generator`` (saved in checkpoints), and the loop runs
inside ``fork_rng`` too, so training leaves the caller's global torch generator untouched.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hecrl_agents.config import ConfigError
from hecrl_agents.encoders.base import (
    autocast,
    images_to_tensor,
    make_encoder,
    read_checkpoint,
    resolve_precision,
    save_checkpoint,
)
from hecrl_agents.encoders.config import EncoderTrainConfig
from hecrl_agents.encoders.frames import ImageStream, fixed_images
from hecrl_agents.encoders.visualise import reconstruction_sheet, write_png
from hecrl_agents.stop_signals import handle_stop_signals, signal_name
from hecrl_data.dataset import Dataset

# May change when a run resumes (they do not change the updates).
# Keys a resumed run may change (the device may not: the noise generators' states are per device).
FREE_KEYS = ("steps", "log_every", "val_every", "image_every", "checkpoint_every", "image_count")


class EncoderTrainer:
    """Owns one encoder run: dataset stream, model, optimiser, logs, images and checkpoints."""

    def __init__(self, config: EncoderTrainConfig, model_config):
        from hecrl_agents.train import resolve_device

        self.config, self.model_config = config, model_config
        if not config.dataset:
            raise ConfigError("no dataset: pass --dataset DIR (a pixel dataset made by hecrl-collect)")
        self.device = resolve_device(config.device)
        self.precision = resolve_precision(config.precision, self.device, config.model)
        self.out = Path(config.out)
        self.dataset = Dataset(config.dataset)
        self.stream = ImageStream(
            self.dataset, "train", config.batch_size, seed=config.seed, block_images=config.block_images
        )
        size = self.stream.image_shape[0]
        if int(model_config.image_size) != size or self.stream.image_shape[1] != size:
            raise ConfigError(
                f"{self.dataset.root} holds "
                f"{self.stream.image_shape[0]}x{self.stream.image_shape[1]} images; "
                f"the {config.model} config has image_size={model_config.image_size}: "
                f"pass --{config.model}.image-size {size}"
            )
        self.steps_per_epoch = config.steps_per_epoch or math.ceil(
            self.stream.epoch_images / config.batch_size
        )
        self.warmup_steps = self.steps_per_epoch if config.warmup_steps is None else config.warmup_steps
        self.noisy_steps = 2 * self.steps_per_epoch if config.noisy_steps is None else config.noisy_steps
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.model = make_encoder(config.model, model_config.to_dict()).to(self.device)
            self._rng_state = torch.get_rng_state()
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(config.seed)
        self.channels_last = bool(config.channels_last)  # None: off (bf16 training is faster without it)
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr, eps=config.adam_eps)
        micro = config.micro_batch
        if micro is None:
            micro = config.batch_size if self.device.type == "cuda" else min(8, config.batch_size)
        if micro < 1 or config.batch_size % micro:
            raise ConfigError(
                f"micro_batch={micro} must be >= 1 and divide batch_size={config.batch_size} (equal parts)"
            )
        self.micro_batch = micro
        split = "val" if self.dataset.episodes("val") else "train"
        self.val_split = split
        self.val_images = fixed_images(self.dataset, split, config.val_images) if config.val_images else None
        self.step = 0
        self.best_val = math.inf
        self.history: list[dict] = []

    # ----- schedule -----
    def lr_at(self, step: int) -> float:
        return self.config.lr * self.config.lr_decay ** (step // self.steps_per_epoch)

    def stage(self, step: int, generator: torch.Generator | None = None) -> dict:
        """The keyword arguments of ``model.loss`` at ``step`` (DLP: its stage and noise generator)."""
        if self.config.model != "dlp":
            return {}
        return {
            "warmup": step < self.warmup_steps,
            "noisy": step < self.noisy_steps,
            "generator": self.generator if generator is None else generator,
        }

    # ----- checkpoints -----
    def checkpoint_path(self, name: str) -> Path:
        return self.out / "checkpoints" / f"{name}.pt"

    def _train_settings(self) -> dict:
        return {
            "train": {k: v for k, v in dataclasses.asdict(self.config).items() if k not in FREE_KEYS},
            "model": self.model_config.to_dict(),
        }

    def save(self, name: str) -> Path:
        return save_checkpoint(
            self.checkpoint_path(name),
            self.model,
            optimizer=self.optimizer.state_dict(),
            step=self.step,
            env_id=self.dataset.env_id,
            env_kwargs=self.dataset.env_kwargs,
            views=self.stream.views,
            dataset=str(self.dataset.root.resolve()),
            train_config=dataclasses.asdict(self.config),
            settings=self._train_settings(),
            stream=self.stream.state(),
            torch_rng=self._rng_state,
            generator=self.generator.get_state(),
            best_val=self.best_val,
            history=self.history,
        )

    def try_resume(self) -> bool:
        path = self.checkpoint_path("latest")
        if not path.is_file():
            return False
        checkpoint = read_checkpoint(path)
        saved, current = checkpoint.get("settings"), self._train_settings()
        if saved != current:
            diff = sorted(
                k
                for part in ("train", "model")
                for k in current[part]
                if saved[part].get(k) != current[part][k]
            )
            raise ConfigError(
                f"{self.out} holds a run with different settings ({', '.join(diff)}); use a new --out"
            )
        self.model.load_state_dict(checkpoint["state_dict"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        self.step = int(checkpoint["step"])
        self.stream.set_state(checkpoint["stream"])
        self._rng_state = checkpoint["torch_rng"]
        self.generator.set_state(checkpoint["generator"])
        self.best_val = float(checkpoint["best_val"])
        self.history = list(checkpoint["history"])
        return True

    # ----- one update, validation, pictures -----
    def _tensor(self, images: np.ndarray) -> torch.Tensor:
        x = images_to_tensor(images, int(self.model_config.image_size), self.device)
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def update(self, images: np.ndarray) -> dict[str, float]:
        """One Adam step on ``images``, with gradients accumulated over micro-batches of equal size (the
        losses are per-image means, so the step equals one on the whole batch up to rounding)."""
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_at(self.step)
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        x = self._tensor(images)
        parts = torch.split(x, self.micro_batch)
        totals: dict[str, float] = {}
        for part in parts:
            with autocast(self.precision, self.device):
                loss, terms = self.model.loss(part, **self.stage(self.step))
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"step {self.step}: the {self.config.model} loss is {float(loss)} ({terms}); "
                    "lower --lr or use --precision fp32"
                )
            (loss * (len(part) / len(x))).backward()
            for key, value in terms.items():
                totals[key] = totals.get(key, 0.0) + value * len(part) / len(x)
        self.optimizer.step()
        return {**totals, "lr": self.lr_at(self.step)}

    @torch.no_grad()
    def validate(self) -> float | None:
        if self.val_images is None:
            return None
        self.model.eval()
        totals, count = {}, 0
        generator = torch.Generator(device=self.device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.config.seed + 1)  # the same noise every time: comparable numbers
            generator.manual_seed(self.config.seed + 1)
            for start in range(0, len(self.val_images), self.config.batch_size):
                chunk = self.val_images[start : start + self.config.batch_size]
                # DLP: always the normal stage; warm-up's glimpse loss is on another scale, and a best.pt
                # chosen by it would be a warm-up model.
                stage = self.stage(self.step, generator)
                if stage:
                    stage.update(warmup=False, noisy=False)
                with autocast(self.precision, self.device):
                    _, terms = self.model.loss(self._tensor(chunk), **stage)
                for k, v in terms.items():
                    totals[k] = totals.get(k, 0.0) + v * len(chunk)
                count += len(chunk)
        self.last_val = {k: v / count for k, v in totals.items()}
        return self.last_val["loss"]

    def write_images(self) -> Path:
        if self.val_images is not None:
            images = self.val_images[: self.config.image_count]
        else:  # fixed images, never the training stream (its position must not depend on pictures)
            images = fixed_images(self.dataset, self.val_split, self.config.image_count)
        self.model.eval()
        with torch.random.fork_rng(devices=[]):
            sheet = reconstruction_sheet(self.model, images, self.device, self.precision)
        return write_png(self.out / "images" / f"step_{self.step:08d}.png", sheet)

    # ----- the loop -----
    def run(self) -> dict:
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        resumed = self.try_resume()
        (self.out / "config.json").write_text(
            json.dumps({"train": dataclasses.asdict(cfg), "model": self.model_config.to_dict()}, indent=2)
        )
        log = CsvLog(self.out / "losses.csv", keep_until=self.step)
        writer = SummaryWriter(str(self.out / "tensorboard"))
        bar = tqdm(
            total=cfg.steps,
            initial=self.step,
            desc=f"{cfg.model} {'(resumed) ' if resumed else ''}",
            unit="update",
            dynamic_ncols=True,
        )
        started, start_step = time.perf_counter(), self.step
        stop: list[int] = []  # a SIGTERM or Ctrl-C: stop after the update in progress, saved
        try:
            with (
                handle_stop_signals(lambda signum, frame: stop.append(signum)),
                torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []),
            ):
                torch.set_rng_state(self._rng_state)
                if self.device.type == "cuda":
                    torch.cuda.manual_seed(cfg.seed + self.step)
                while self.step < cfg.steps:
                    terms = self.update(self.stream.next_batch())
                    self.step += 1
                    self._rng_state = torch.get_rng_state()
                    bar.update(1)
                    last = self.step == cfg.steps
                    if self.step % cfg.log_every == 0 or last:
                        rate = (self.step - start_step) / (time.perf_counter() - started)
                        terms["images_per_second"] = rate * cfg.batch_size
                        for key, value in terms.items():
                            writer.add_scalar(f"train/{key}", value, self.step)
                        log.write({"step": self.step, "split": "train", **terms})
                        bar.set_postfix(loss=f"{terms['loss']:.4g}")
                    if self.step % cfg.val_every == 0 or last:
                        val = self.validate()
                        if val is not None:
                            for key, value in self.last_val.items():
                                writer.add_scalar(f"val/{key}", value, self.step)
                            log.write({"step": self.step, "split": "val", **self.last_val})
                            self.history.append({"step": self.step, "val_loss": val})
                            if val < self.best_val:
                                self.best_val = val
                                self.save("best")
                    if self.step % cfg.image_every == 0 or last:
                        self.write_images()
                    if self.step % cfg.checkpoint_every == 0 or last:
                        self.save("latest")
                    if stop and self.step < cfg.steps:
                        self.write_images()  # what the model looks like where it stopped
                        self.save("latest")  # nothing lost: the same command resumes from this update
                        bar.write(f"stopped at update {self.step}: saved {self.checkpoint_path('latest')}")
                        raise KeyboardInterrupt(signal_name(stop[0]))
        finally:
            bar.close()
            writer.close()
            log.close()
            self.stream.close()
        return {"step": self.step, "best_val_loss": self.best_val, "run": str(self.out)}


class CsvLog:
    """Rows of loss terms; a resumed run first drops the rows written after its checkpoint."""

    def __init__(self, path: Path, keep_until: int):
        self.path = path
        rows = []
        if path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= keep_until]
        self.rows = rows
        self.columns = list(rows[0]) if rows else []
        self._rewrite()

    def _rewrite(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            if self.columns:
                writer.writeheader()
                writer.writerows(self.rows)
        tmp.replace(self.path)

    def write(self, row: dict) -> None:
        row = {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
        self.rows.append(row)
        new = [k for k in row if k not in self.columns]
        if new:
            self.columns += new
            self._rewrite()
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore").writerow(row)

    def close(self) -> None:
        pass
