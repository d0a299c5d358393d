"""The input contract of the image encoders' tensor methods, checked where images enter them.

Both models (DLP and VQ-VAE) take float (N, 3, S, S) tensors in [0, 1], channels first. Integer tensors
are refused rather than converted: a uint8 frame's range (0-255) and a label-like 0/1 tensor cannot be
told apart, and guessing would train or encode on silently wrong values. ``images_to_tensor`` (base.py)
is the deliberate conversion of uint8 (..., H, W, 3) frames as the envs give them.
"""

from __future__ import annotations

import torch


def check_image_batch(images, image_size: int, model: str) -> None:
    """Raise TypeError / ValueError, naming the value and the fix, unless ``images`` is a float tensor
    (N, 3, image_size, image_size); ``model`` names the caller in the message."""
    expected = f"the {model} expects (N, 3, {image_size}, {image_size}) float images in [0, 1]"
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"{model}: images must be a torch.Tensor; got {type(images).__name__}; {expected}")
    shape = tuple(images.shape)
    if images.dim() != 4:
        raise ValueError(f"{model}: images of shape {shape} are not a 4-D batch; {expected}")
    if shape[1] != 3:
        hint = " (channels-last? use images.permute(0, 3, 1, 2))" if shape[-1] == 3 else ""
        raise ValueError(f"{model}: images of shape {shape}{hint}; {expected}")
    if shape[2:] != (image_size, image_size):
        raise ValueError(
            f"{model}: image size {shape[2:]} != config.image_size ({image_size}, {image_size}); resize the "
            "images or build the model with another image_size"
        )
    if not images.is_floating_point():
        raise ValueError(
            f"{model}: images have dtype {images.dtype}; {expected} (uint8 images: divide by 255, or "
            "convert uint8 (N, H, W, 3) frames with hecrl_agents.encoders.images_to_tensor)"
        )
