"""The image subcommands of ``hecrl-train`` (key=value arguments, as for the agents).

hecrl-train encoder dataset=PIXEL_DIR model=dlp|vqvae out=RUN [preset=ppp-cube/dlp steps=... ...]
hecrl-train encode encoder=RUN/checkpoints/best.pt dataset=PIXEL_DIR out=LATENT_DIR [batch_size=64 ...]
hecrl-train pipeline out=runs/pipeline [...]          (see hecrl_agents.pipeline)
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

from hecrl_agents.config import ConfigError, all_keys, parse_overrides, set_key
from hecrl_agents.encoders.base import EncoderError
from hecrl_data.episode_file import DatasetError


@dataclass
class EncodeConfig:
    """Write a latent dataset from a pixel dataset with a trained encoder."""

    encoder: str = ""
    """Encoder checkpoint (hecrl-train encoder writes RUN/checkpoints/{latest,best}.pt)."""
    dataset: str = ""
    """Pixel dataset directory."""
    out: str = ""
    """Latent dataset directory to write (running again completes an interrupted one)."""
    device: str = "cpu"
    """cpu or cuda."""
    precision: str = "auto"
    """fp32, bf16 or auto (bf16 where native); recorded, and used again when hecrl-eval encodes online."""
    batch_size: int = 64
    """Images per encoder call."""
    allow_other_env: bool = False
    """Encode with an encoder trained on another env's images (normally an error)."""
    storage_dtype: str = "float32"
    """Stored latent dtype: float32, or float16 (half the disk and memory); recorded; batches are float32."""


def _usage(command: str, cls) -> str:
    return f"usage: hecrl-train {command} key=value ...\nkeys: " + ", ".join(all_keys(cls))


def train_encoder(argv: list[str]) -> int:
    from hecrl_agents.encoders.config import ENCODER_PRESETS, EncoderTrainConfig, build_encoder_config
    from hecrl_agents.encoders.training import EncoderTrainer

    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        print(_usage("encoder", EncoderTrainConfig) + ", dlp.<key>, vqvae.<key>")
        print("presets: " + ", ".join(ENCODER_PRESETS))
        return 0
    config_file = None
    if argv and argv[0] == "--config":
        config_file, argv = argv[1], argv[2:]
    train, model = build_encoder_config(config_file, argv)
    result = EncoderTrainer(train, model).run()
    print(json.dumps(result, indent=2))
    print(
        f"checkpoints in {train.out}/checkpoints, losses in {train.out}/losses.csv, "
        f"images in {train.out}/images"
    )
    return 0


def encode(argv: list[str]) -> int:
    from hecrl_agents.encoders.latent_dataset import encode_dataset

    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        print(_usage("encode", EncodeConfig))
        return 0
    config = EncodeConfig()
    for key, value in parse_overrides(argv).items():
        set_key(config, key, value)
    for key in ("encoder", "dataset", "out"):
        if not getattr(config, key):
            raise ConfigError(f"hecrl-train encode needs {key}=...; {_usage('encode', EncodeConfig)}")
    dataset = encode_dataset(
        config.encoder,
        config.dataset,
        config.out,
        device=config.device,
        precision=config.precision,
        batch_size=config.batch_size,
        allow_other_env=config.allow_other_env,
        storage_dtype=config.storage_dtype,
    )
    summary = dataset.summary()
    print(json.dumps({k: summary[k] for k in ("path", "env_id", "episodes_present", "keys")}, indent=2))
    return 0


def pipeline(argv: list[str]) -> int:
    from hecrl_agents.pipeline import main as run_pipeline

    return run_pipeline(argv)


SUBCOMMANDS = {"encoder": train_encoder, "encode": encode, "pipeline": pipeline}


def main(command: str, argv: list[str]) -> None:
    from hecrl_agents.malloc import tune_malloc

    tune_malloc()
    try:
        code = SUBCOMMANDS[command](argv)
    except (ConfigError, DatasetError, EncoderError, FileNotFoundError, FloatingPointError) as error:
        print(f"error: {error}", file=sys.stderr)
        code = 2
    sys.exit(code)
