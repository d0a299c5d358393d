"""What every image encoder shares: the registry, checkpoints, image conversion, frozen batched encoding.

An encoder is a ``torch.nn.Module`` with ``kind`` ("dlp" or "vqvae"), a ``config`` dataclass with
``to_dict``/``from_dict``, ``loss(images)``, ``encode(images)`` and ``reconstruct(images)``; images are
float (N, 3, H, W) in [0, 1]. ``encode`` gives (N, K, 14) particles (DLP) or (N, D) flat latents (VQ-VAE).

Checkpoint file (``torch.save`` of a dict, written atomically)::

    {"format": 1, "kind", "config" (the model config dict), "state_dict", "optimizer", "step",
     "env_id", "env_kwargs", "views", "image_size", "train_config", "stream", "torch_rng", "history"}
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path

import numpy as np
import torch

from hecrl_agents.precision import native_bfloat16

CHECKPOINT_FORMAT = 1
PRECISIONS = ("auto", "fp32", "bf16")


class EncoderError(ValueError):
    """An encoder checkpoint, setting or input that does not fit what was asked."""


# ----- registry -----
def encoder_classes(kind: str):
    """(model class, config class) of an encoder kind; DLP is imported only when asked for."""
    if kind == "vqvae":
        from hecrl_agents.encoders.vqvae import VQVAE, VQVAEConfig

        return VQVAE, VQVAEConfig
    if kind == "dlp":
        try:
            from hecrl_agents.encoders.dlp import DLP, DLPConfig
        except ImportError as error:
            raise EncoderError(f"the DLP encoder is not available ({error})") from error
        return DLP, DLPConfig
    raise EncoderError(f"encoder kind {kind!r} is not one of ('dlp', 'vqvae')")


def make_encoder(kind: str, config: dict | None = None) -> torch.nn.Module:
    """An untrained encoder of ``kind`` built from a config dict (the config class's ``to_dict``)."""
    model_cls, config_cls = encoder_classes(kind)
    try:
        cfg = config_cls.from_dict(dict(config or {}))
    except (TypeError, ValueError) as error:
        raise EncoderError(f"{kind} config {config}: {error}") from error
    return model_cls(cfg)


def num_particles(model: torch.nn.Module) -> int | None:
    """K per view of a DLP model, None for flat encoders."""
    return getattr(model.config, "num_particles", None) if model.kind == "dlp" else None


# ----- checkpoints -----
def save_checkpoint(path: str | Path, model: torch.nn.Module, **fields) -> Path:
    """Write ``model`` and ``fields`` (optimizer, step, env_id, views, ...) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "kind": model.kind,
        "config": model.config.to_dict(),
        "state_dict": model.state_dict(),
        "image_size": int(model.config.image_size),
        **fields,
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(checkpoint, tmp)
    os.replace(tmp, path)  # a crash mid-save never leaves a torn checkpoint
    return path


def read_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"encoder checkpoint {path} does not exist (hecrl-train encoder ... writes one)"
        )
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(checkpoint, dict) or "kind" not in checkpoint or "state_dict" not in checkpoint:
        raise EncoderError(
            f"{path} is not an encoder checkpoint (no 'kind'/'state_dict'); is it an agent checkpoint?"
        )
    if checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise EncoderError(
            f"{path}: checkpoint format {checkpoint.get('format')!r}, expected {CHECKPOINT_FORMAT}"
        )
    return checkpoint


def _bare_id(env_id: str | None) -> str | None:
    return None if env_id is None else env_id.split(":")[-1]


def load_encoder(
    path: str | Path,
    *,
    expect_env_id: str | None = None,
    expect_num_particles: int | None = None,
    expect_kind: str | None = None,
    device: str | torch.device = "cpu",
) -> tuple[torch.nn.Module, dict]:
    """The frozen (eval mode) encoder stored at ``path`` and its checkpoint dict.

    ``expect_*`` check that the checkpoint was trained for that env (module prefix ignored), has that
    many particles per view (DLP), or is of that kind; a mismatch raises EncoderError naming both."""
    checkpoint = read_checkpoint(path)
    kind = checkpoint["kind"]
    if expect_kind is not None and kind != expect_kind:
        raise EncoderError(f"{path} holds a {kind} encoder; expected a {expect_kind} encoder")
    saved_env = checkpoint.get("env_id")
    if expect_env_id is not None and saved_env is not None and _bare_id(saved_env) != _bare_id(expect_env_id):
        raise EncoderError(
            f"{path} was trained on {saved_env!r} images, not {expect_env_id!r}; "
            "train an encoder on this env's pixels (hecrl-train encoder --dataset ...) "
            "or pass the right checkpoint"
        )
    config = dict(checkpoint["config"])
    config.pop("perceptual_weights", None)  # a training-only loss: a frozen encoder never needs its file
    model = make_encoder(kind, config)
    if expect_num_particles is not None:
        k = num_particles(model)
        if k != expect_num_particles:
            raise EncoderError(
                f"{path} is a {kind} encoder with {k} particles per view; expected {expect_num_particles}"
            )
    model.load_state_dict(checkpoint["state_dict"])
    return model.to(device).eval().requires_grad_(False), checkpoint


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


# ----- images -----
def images_to_tensor(images: np.ndarray, image_size: int | None = None, device="cpu") -> torch.Tensor:
    """uint8 frames (..., H, W, 3) as float (N, 3, H, W) in [0, 1], every leading axis flattened."""
    images = np.asarray(images)
    if images.dtype != np.uint8:
        raise EncoderError(
            f"images of dtype {images.dtype}; expected uint8 frames (..., H, W, 3) as envs give"
        )
    if images.ndim < 3:
        raise EncoderError(f"images of shape {images.shape}; expected (..., H, W, 3)")
    if images.shape[-1] != 3:
        hint = " (channels first? pass frames channels last, (..., H, W, 3))" if images.shape[-3] == 3 else ""
        raise EncoderError(f"images of shape {images.shape}: the last axis must be the 3 RGB channels{hint}")
    h, w = images.shape[-3:-1]
    if image_size is not None and (h, w) != (image_size, image_size):
        raise EncoderError(
            f"images of {h}x{w} pixels; the encoder takes {image_size}x{image_size} "
            f"(make the env with image_size={image_size} or train an encoder for {h}x{w})"
        )
    flat = torch.from_numpy(np.ascontiguousarray(images.reshape(-1, h, w, 3))).to(device)
    return flat.permute(0, 3, 1, 2).float().div_(255.0)


def tensor_to_images(images: torch.Tensor) -> np.ndarray:
    """float (N, 3, H, W) in [0, 1] as uint8 (N, H, W, 3), clamped first (no wrap-around)."""
    x = images.detach().float().clamp(0.0, 1.0).mul(255.0).round().to(torch.uint8)
    return x.permute(0, 2, 3, 1).cpu().numpy()


# ----- precision -----
def resolve_precision(precision: str, device: torch.device | str, kind: str | None = None) -> str:
    """ "auto" -> bf16 autocast where the device computes it natively (AMX/AVX512-BF16 CPUs, CUDA; not
    AVX-512 alone, where oneDNN emulates it, slower than fp32), else fp32. For DLP, "auto" adds no outer
    autocast: DLPConfig.precision decides which of its parts run in bf16 (positions and rendering need
    float32)."""
    if precision not in PRECISIONS:
        raise EncoderError(f"precision={precision!r} is not one of {PRECISIONS}")
    if precision != "auto":
        return precision
    if kind == "dlp":
        return "fp32"
    return "bf16" if native_bfloat16(torch.device(device).type) else "fp32"


def autocast(precision: str, device: torch.device | str):
    """A bf16 autocast context for ``precision="bf16"``, else a no-op."""
    device = torch.device(device)
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


class FrozenEncoder:
    """A trained encoder in inference mode: uint8 frames in, float32 latents out, in batches.

    The latent dataset writer and the evaluation wrapper both encode through this class, so offline
    and online latents come from the same computation (same precision and memory layout)."""

    def __init__(
        self,
        model: torch.nn.Module,
        device: str | torch.device = "cpu",
        precision: str = "auto",
        channels_last: bool | None = None,
        batch_size: int = 64,
    ):
        self.device = torch.device(device)
        self.precision = resolve_precision(precision, self.device, model.kind)
        self.channels_last = (model.kind == "vqvae") if channels_last is None else channels_last
        self.model = model.to(self.device).eval().requires_grad_(False)
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        if batch_size < 1:
            raise EncoderError(f"batch_size={batch_size} must be >= 1")
        self.batch_size = batch_size
        self.kind = model.kind
        self.image_size = int(model.config.image_size)

    @classmethod
    def from_checkpoint(
        cls, path, *, expect_env_id=None, expect_num_particles=None, **kwargs
    ) -> FrozenEncoder:
        model, _ = load_encoder(
            path, expect_env_id=expect_env_id, expect_num_particles=expect_num_particles, device="cpu"
        )
        return cls(model, **kwargs)

    def settings(self) -> dict:
        return {"precision": self.precision, "channels_last": self.channels_last}

    def _tensor(self, images: np.ndarray) -> torch.Tensor:
        x = images_to_tensor(images, self.image_size, self.device)
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    @torch.no_grad()
    def encode_images(self, images: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) -> float32 (N, K, 14) (DLP) or (N, D) (VQ-VAE)."""
        x = self._tensor(images)
        parts = []
        for start in range(0, len(x), self.batch_size):
            with autocast(self.precision, self.device):
                parts.append(self.model.encode(x[start : start + self.batch_size]).float())
        return torch.cat(parts).cpu().numpy()

    def encode_observation(self, views: np.ndarray) -> np.ndarray:
        """uint8 (V, H, W, 3) -> (V * K, 14) / (V * D,); (B, V, H, W, 3) -> (B, V * K, 14) / (B, V * D)."""
        views = np.asarray(views)
        if views.ndim not in (4, 5):
            raise EncoderError(
                f"views of shape {views.shape}; expected (V, H, W, 3) or (B, V, H, W, 3) uint8"
            )
        lead = views.shape[:1] if views.ndim == 5 else ()
        latents = self.encode_images(views.reshape(-1, *views.shape[-3:]))
        tail = (-1, latents.shape[-1]) if self.kind == "dlp" else (-1,)  # views joined on the entity axis
        out = latents.reshape(*lead, *tail)
        return np.ascontiguousarray(out, dtype=np.float32)


def encode_observation(encoder, views: np.ndarray) -> np.ndarray:
    """Encode one observation's views (V, H, W, 3) or a batch (B, V, H, W, 3), all views in one batch:
    (V*K, 14) particles for DLP (view 0 first), (V*D,) flat latents for VQ-VAE."""
    if not isinstance(encoder, FrozenEncoder):
        encoder = FrozenEncoder(encoder)
    return encoder.encode_observation(views)
