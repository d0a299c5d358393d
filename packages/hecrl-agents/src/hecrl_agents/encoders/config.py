"""Image-encoder settings: ``EncoderTrainConfig`` and per-env presets (``hecrl-train encoder``), and
``EncodeConfig`` (``hecrl-train encode``).

Training keys (``steps``, ``batch_size`` ...) are fields of ``EncoderTrainConfig``; model keys are
prefixed by the model kind and set fields of its config dataclass (dotted keys ``dlp.num_particles``,
``vqvae.base_channels``, ``vqvae.channel_mult`` = "1,2,2" or [1, 2, 2] in files and presets; on the
command line ``--dlp.num-particles 24``, ``--vqvae.channel-mult 1 2 2``).

The reference schedules by epochs of its truncated data (quirk Q10: DLP saw 400 images per episode
folder, VQ-VAE 50). Here an epoch is all frames, so the schedule is in steps: ``steps_per_epoch`` is
the reference's epoch length on the paper's dataset (e.g. PPP-Cube DLP: 2,500 folders x 400 images
/ batch 32 = 31,250 steps), the learning rate is multiplied by ``lr_decay`` after every such "epoch",
DLP's warm-up stage lasts ``warmup_steps`` (one epoch) and its noisy stage ``noisy_steps`` (two).
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass
from typing import Literal

from hecrl_agents.config import ConfigError, parse_overrides, read_file, set_key

ModelName = Literal["dlp", "vqvae"]
MODELS = typing.get_args(ModelName)


@dataclass
class EncoderTrainConfig:
    """One training run of an image encoder on a pixel dataset."""

    dataset: str = ""
    """Pixel dataset directory (hecrl-collect ... --obs-type pixels)."""
    model: ModelName = "dlp"
    """Which encoder: dlp (entity particles) or vqvae (flat latents)."""
    preset: str | None = None
    """Preset (hecrl-train encoder --help lists them), applied before the config file and the flags."""
    out: str = "runs/encoder"
    """Run directory: config.json, checkpoints/, losses.csv, tensorboard/, images/."""
    steps: int = 100_000
    """Gradient updates."""
    batch_size: int = 32
    """Images per update (single views, both views of a frame mixed in the stream)."""
    micro_batch: int | None = None
    """Gradient accumulation in parts of this many images (must divide batch_size); None: 8 on CPU
    (large convolution batches are several times slower per image there), the whole batch on CUDA."""
    lr: float = 2e-4
    """Adam learning rate at step 0."""
    adam_eps: float = 1e-4
    """Adam epsilon (the reference's, large on purpose)."""
    lr_decay: float = 0.95
    """Learning-rate factor applied every steps_per_epoch updates (StepLR)."""
    steps_per_epoch: int = 31_250
    """Updates per schedule epoch (0 = one pass over the training images)."""
    warmup_steps: int | None = None
    """DLP: updates of the warm-up stage (glimpse-only reconstruction); None = one epoch."""
    noisy_steps: int | None = None
    """DLP: updates of the noisy-scale stage, counted from step 0; None = two epochs."""
    seed: int = 0
    """Seeds the model initialisation, the image order and the model's sampling noise."""
    device: str = "cpu"
    """cpu or cuda."""
    precision: str = "auto"
    """fp32, bf16 (autocast; weights and optimiser stay fp32) or auto (VQ-VAE: bf16 where native, i.e. AMX
    CPUs and CUDA; DLP: as its dlp.precision says)."""
    channels_last: bool | None = None
    """Channels-last layout of the VQ-VAE's training batches (None: off, faster for bf16 training on CPU;
    DLP has its own dlp.channels_last)."""
    log_every: int = 50
    """Loss terms to TensorBoard and losses.csv every this many updates."""
    val_every: int = 1000
    """Validation loss on the val split every this many updates (and at the end)."""
    val_images: int = 256
    """Fixed validation images (from the val split; the train split when it has no val episodes)."""
    image_every: int = 1000
    """Reconstruction PNG (input | reconstruction | particles) every this many updates (and at the end)."""
    image_count: int = 8
    """Rows of the reconstruction PNG."""
    checkpoint_every: int = 1000
    """Write checkpoints/latest.pt every this many updates (and at the end)."""
    block_images: int = 2048
    """Images decompressed and shuffled together (shuffle window; about 100 MB at 128x128)."""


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


_REF_EPOCH_DLP = {"ppp-cube": 2_500 * 400 // 32, "scene": 333 * 400 // 32, "push-tetris": 833 * 400 // 32}
_REF_EPOCH_VQ = {"ppp-cube": 2_500 * 50 // 32, "scene": 333 * 50 // 32, "push-tetris": 833 * 50 // 32}
_PARTICLES = {"ppp-cube": 20, "scene": 24, "push-tetris": 20}  # K per view (spec section 2.1)

ENCODER_PRESETS: dict[str, dict] = {}
for _env in _PARTICLES:
    ENCODER_PRESETS[f"{_env}/dlp"] = {
        "model": "dlp",
        "steps_per_epoch": _REF_EPOCH_DLP[_env],
        "steps": 250 * _REF_EPOCH_DLP[_env],  # the reference's 250 epochs
        "dlp.num_particles": _PARTICLES[_env],
    }
    ENCODER_PRESETS[f"{_env}/vqvae"] = {
        "model": "vqvae",
        "steps_per_epoch": _REF_EPOCH_VQ[_env],
        "steps": 150 * _REF_EPOCH_VQ[_env],  # the reference's 150 epochs
    }
# A few CPU minutes: small models, so the whole image pipeline can be exercised anywhere.
_SMOKE = {
    "steps": 200,
    "batch_size": 16,
    "steps_per_epoch": 100,
    "warmup_steps": 20,
    "noisy_steps": 40,
    "log_every": 10,
    "val_every": 100,
    "val_images": 32,
    "image_every": 100,
    "checkpoint_every": 100,
    "block_images": 512,
}
ENCODER_PRESETS["smoke/dlp"] = {"model": "dlp", **_SMOKE}
ENCODER_PRESETS["smoke/vqvae"] = {
    "model": "vqvae",
    **_SMOKE,
    "lr": 1e-3,
    "vqvae.base_channels": 16,
    "vqvae.channel_mult": "1,2,2,2,2",
    "vqvae.num_res_blocks": 1,
    "vqvae.z_channels": 32,
    "vqvae.groups": 8,
    "vqvae.codebook_size": 512,
}


def _model_config_class(model: str):
    from hecrl_agents.encoders.base import EncoderError, encoder_classes

    try:
        return encoder_classes(model)[1]
    except EncoderError as error:
        raise ConfigError(f"model={model}: {error}") from error


# DLPConfig fields for users of dlp.make_optimizer / stage_flags; hecrl-train encoder has its own keys.
TRAINER_OWNED = {
    "lr": "lr",
    "adam_eps": "adam_eps",
    "lr_decay": "lr_decay",
    "warmup_epochs": "warmup_steps",
    "noisy_epochs": "noisy_steps",
}


def _set_model_key(config, key: str, value) -> None:
    name = key.split(".", 1)[1]
    if key.startswith("dlp.") and name in TRAINER_OWNED:
        raise ConfigError(
            f"{key} is not used by hecrl-train encoder, which schedules training itself: "
            f"set {TRAINER_OWNED[name]} instead"
        )
    hints = typing.get_type_hints(type(config))
    fields = {f.name for f in dataclasses.fields(config)}
    if name not in fields:
        close = difflib.get_close_matches(name, sorted(fields), n=1, cutoff=0.5)
        hint = f"; did you mean '{key.split('.')[0]}.{close[0]}'?" if close else ""
        raise ConfigError(f"unknown model key {key!r}{hint}; {type(config).__name__} has {sorted(fields)}")
    kind = hints[name]
    if typing.get_origin(kind) is tuple:
        items = value if isinstance(value, (list, tuple)) else str(value).strip("()[] ").split(",")
        try:
            setattr(config, name, tuple(int(str(v).strip()) for v in items if str(v).strip()))
        except ValueError as error:
            raise ConfigError(f"{key}={value!r}: expected comma-separated integers, e.g. 1,2,2") from error
        return
    set_key(config, name, value)


def build_encoder_config(
    file: str | None = None, overrides: list[str] | None = None, base: dict | None = None
):
    """(EncoderTrainConfig, model config dataclass): defaults, preset, ``base`` (a dotted-key mapping),
    ``file``, then ``overrides`` (``key=value`` strings)."""
    merged: dict = dict(base or {})
    if file:
        merged.update(read_file(file))
    merged.update(parse_overrides(overrides or []))
    layered: dict = {}
    preset = merged.get("preset")
    if preset is not None:
        if preset not in ENCODER_PRESETS:
            close = difflib.get_close_matches(str(preset), ENCODER_PRESETS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(
                f"unknown encoder preset {preset!r}{hint}; presets: {', '.join(ENCODER_PRESETS)}"
            )
        layered.update(ENCODER_PRESETS[preset])
    layered.update(merged)
    train = EncoderTrainConfig()
    model_keys = {}
    for key, value in layered.items():
        if key.split(".")[0] in MODELS and "." in key:
            model_keys[key] = value
        else:
            set_key(train, key, value)
    wrong = sorted(k for k in model_keys if not k.startswith(train.model + "."))
    if wrong:
        raise ConfigError(f"keys {wrong} are for another model than model={train.model}")
    model_config = _model_config_class(train.model)()
    for key, value in model_keys.items():
        _set_model_key(model_config, key, value)
    return train, validated(train, model_config)


def validated(train: EncoderTrainConfig, model_config):
    """``model_config`` rebuilt through its class's checks (``from_dict``, ``__post_init__``)."""
    if train.model not in MODELS:
        raise ConfigError(f"model={train.model!r} is not one of {MODELS}")
    try:
        return _model_config_class(train.model).from_dict(model_config.to_dict())
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{train.model} settings: {error}") from error
