"""Opt-in perceptual loss for the VQ-VAE from VGG16 weights the user provides (never downloaded).

The distance is LPIPS-shaped (spec section 5.6): VGG16 features at relu1_2, relu2_2, relu3_3, relu4_3
and relu5_3 of both images, each unit-normalised over channels, squared differences summed over
channels and averaged over positions, then averaged over the five layers with equal weights (LPIPS'
learned 1x1 layer weights are not used: they would be a second download). Inputs are in [-1, 1].
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

# VGG16 "features": conv widths, "M" = max-pool; the taps are the ReLUs before pools 1-4 and the last.
_VGG16 = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512)
_TAPS = (3, 8, 15, 22, 29)  # indices of relu1_2, relu2_2, relu3_3, relu4_3, relu5_3 in torchvision's layout
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def _vgg16_features() -> nn.Sequential:
    layers: list[nn.Module] = []
    c_in = 3
    for item in _VGG16:
        if item == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c_in, int(item), 3, padding=1), nn.ReLU(inplace=False)]
            c_in = int(item)
    return nn.Sequential(*layers)


def check_weights_file(path: str | Path) -> Path:
    """``path`` as a Path if it is a file; else a FileNotFoundError that says nothing is downloaded."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"perceptual_weights={str(path)!r} does not exist; pass the path of a VGG16 state dict you "
            "provide (torchvision's vgg16 keys), or leave perceptual_weights unset for the L1 + VQ loss "
            "(nothing is ever downloaded)"
        )
    return path


class PerceptualLoss(nn.Module):
    """Frozen VGG16 feature distance; ``weights``: a state dict file (``features.N.weight`` keys)."""

    def __init__(self, weights: str | Path):
        super().__init__()
        path = check_weights_file(weights)
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        features = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
        self.features = _vgg16_features()
        missing, unexpected = self.features.load_state_dict(features, strict=False)
        if missing or not features:
            raise ValueError(
                f"{path} is not a VGG16 state dict: missing {missing[:4] or 'every features.* key'}; "
                "expected torchvision's vgg16 key names (features.0.weight, ...)"
            )
        self.features.requires_grad_(False).eval()
        # ImageNet normalisation expressed for inputs in [-1, 1].
        self.register_buffer("shift", (torch.tensor(_IMAGENET_MEAN) * 2 - 1).view(1, 3, 1, 1))
        self.register_buffer("scale", (torch.tensor(_IMAGENET_STD) * 2).view(1, 3, 1, 1))

    def _taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        h = (x - self.shift) / self.scale
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in _TAPS:
                out.append(h / (h.norm(dim=1, keepdim=True) + 1e-10))
            if i >= _TAPS[-1]:
                break
        return out

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        losses = [((a - b) ** 2).sum(1).mean() for a, b in zip(self._taps(x), self._taps(y), strict=True)]
        return torch.stack(losses).mean()
