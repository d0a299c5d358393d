"""``hecrl-train encoder`` and ``hecrl-train encode``: train an image encoder, write a latent dataset.

hecrl-train encoder --preset ppp-cube/dlp --dataset data/ppp3-pix --out runs/ppp3-dlp
hecrl-train encoder --preset ppp-cube/vqvae --dataset data/ppp3-pix --out runs/ppp3-vq --vqvae.groups 16
hecrl-train encode --encoder runs/ppp3-dlp/checkpoints/best.pt --dataset data/ppp3-pix --out data/ppp3-dlp
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Annotated

import tyro

from hecrl_agents.cli.common import ERRORS, fail, file_defaults
from hecrl_agents.config import ConfigError
from hecrl_agents.encoders.config import (
    ENCODER_PRESETS,
    TRAINER_OWNED,
    EncodeConfig,
    EncoderTrainConfig,
    build_encoder_config,
    validated,
)
from hecrl_agents.encoders.dlp import DLPConfig
from hecrl_agents.encoders.vqvae import VQVAEConfig
from hecrl_agents.malloc import tune_malloc
from hecrl_data.cli.command import as_instance, only_keys, parse

# DLP's optimiser fields serve dlp.make_optimizer users; the trainer schedules with its own keys (lr ...).
DLPKeys = only_keys(DLPConfig, [f.name for f in dataclasses.fields(DLPConfig) if f.name not in TRAINER_OWNED])


@dataclass
class EncoderCommand:
    """Train an image encoder (DLPv2 particles or VQ-VAE latents) on a pixel dataset, resumably."""

    train: Annotated[EncoderTrainConfig, tyro.conf.arg(name="")]
    dlp: DLPKeys = field(default_factory=DLPKeys)
    """DLPv2 model (--model dlp)."""
    vqvae: VQVAEConfig = field(default_factory=VQVAEConfig)
    """VQ-VAE model (--model vqvae)."""

    def model_config(self):
        """The chosen model's config; the other model's keys must keep their defaults."""
        chosen, other = ("dlp", "vqvae") if self.train.model == "dlp" else ("vqvae", "dlp")
        if getattr(self, other) != type(getattr(self, other))():
            raise ConfigError(f"--{other}.* keys are for another model than --model {self.train.model}")
        return validated(self.train, getattr(self, chosen))


def _encoder_defaults(values: dict) -> EncoderCommand:
    layers = [f"{flag[2:]}={values[flag]}" for flag in ("--preset", "--model") if values[flag]]
    train, model = build_encoder_config(values["--config"], layers)
    if train.model == "dlp":
        return EncoderCommand(train=train, dlp=as_instance(DLPKeys, model))
    return EncoderCommand(train=train, vqvae=model)


def _show(command: EncoderCommand) -> dict:
    """In the form --config reads: training keys, then the model's keys under its name."""
    model = command.model_config().to_dict()
    if command.train.model == "dlp":
        model = {k: v for k, v in model.items() if k not in TRAINER_OWNED}
    return {**dataclasses.asdict(command.train), command.train.model: model}


def train_encoder(argv: list[str]) -> None:
    from hecrl_agents.encoders.training import EncoderTrainer

    command = parse(
        EncoderCommand,
        argv,
        prog="hecrl-train encoder",
        description=EncoderCommand.__doc__ + " Presets: " + ", ".join(ENCODER_PRESETS),
        prescan_flags=("--preset", "--model"),
        config_file=True,
        defaults=_encoder_defaults,
        show=_show,
    )
    train = command.train
    result = EncoderTrainer(train, command.model_config()).run()
    print(json.dumps(result, indent=2))
    print(
        f"checkpoints in {train.out}/checkpoints, losses in {train.out}/losses.csv, "
        f"images in {train.out}/images"
    )


def encode(argv: list[str]) -> None:
    from hecrl_agents.encoders.latent_dataset import encode_dataset

    config = parse(
        EncodeConfig, argv, prog="hecrl-train encode", config_file=True, defaults=file_defaults(EncodeConfig)
    )
    for key in ("encoder", "dataset", "out"):
        if not getattr(config, key):
            raise ConfigError(f"hecrl-train encode needs --{key} (see hecrl-train encode --help)")
    dataset = encode_dataset(
        config.encoder,
        config.dataset,
        config.out,
        device=config.device,
        precision=config.precision,
        batch_size=config.batch_size,
        allow_other_env=config.allow_other_env,
    )
    summary = dataset.summary()
    print(json.dumps({k: summary[k] for k in ("path", "env_id", "episodes_present", "keys")}, indent=2))


def main(command: str, argv: list[str]) -> None:
    """``hecrl-train encoder ...`` or ``hecrl-train encode ...``."""
    try:
        tune_malloc()
        (train_encoder if command == "encoder" else encode)(argv)
    except ERRORS as error:
        fail(error)
