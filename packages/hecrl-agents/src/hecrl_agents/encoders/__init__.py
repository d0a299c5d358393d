"""Image encoders (DLPv2 particles, VQ-VAE latents) and the pipeline from pixels to latent datasets.

- ``make_encoder(kind, config)``, ``load_encoder(path, ...)``, ``save_checkpoint``: models and files
- ``images_to_tensor``, ``FrozenEncoder``, ``encode_observation``: uint8 views in, latents out
- ``encode_dataset``: a pixel dataset -> a latent dataset (``hecrl-train encode``)
- ``EncodedObservation``: the same encoding online, as a Gymnasium wrapper (``hecrl-eval``)
- ``EncoderTrainer``: ``hecrl-train encoder``

The DLP model lives in ``hecrl_agents.encoders.dlp`` and is imported only when a DLP is asked for.
"""

from hecrl_agents.encoders.base import (
    EncoderError,
    FrozenEncoder,
    encode_observation,
    images_to_tensor,
    load_encoder,
    make_encoder,
    save_checkpoint,
    tensor_to_images,
)
from hecrl_agents.encoders.vqvae import VQVAE, VQVAEConfig

__all__ = [
    "VQVAE",
    "EncoderError",
    "FrozenEncoder",
    "VQVAEConfig",
    "encode_dataset",
    "EncodedObservation",
    "EncoderTrainer",
    "encode_observation",
    "images_to_tensor",
    "load_encoder",
    "make_encoder",
    "save_checkpoint",
    "tensor_to_images",
]


def __getattr__(name: str):
    if name == "encode_dataset":
        from hecrl_agents.encoders.latent_dataset import encode_dataset

        return encode_dataset
    if name == "EncodedObservation":
        from hecrl_agents.encoders.wrapper import EncodedObservation

        return EncodedObservation
    if name == "EncoderTrainer":
        from hecrl_agents.encoders.training import EncoderTrainer

        return EncoderTrainer
    raise AttributeError(f"module 'hecrl_agents.encoders' has no attribute {name!r}")
