"""VQ-VAE image encoder for the flat baselines (IQL/HIQL on images): ../shared/spec/encoders.md section 5.

A 128x128 view becomes a 16 x 8 x 8 grid of codebook vectors (embedding dim 16, dictionary 2048),
flattened channel-major to 1024 numbers. Images enter in [0, 1] and are scaled to [-1, 1] inside.

Differences from the reference (documented in docs/agents.md, "Image observations"):

- The training loss is L1 + the VQ loss; no pretrained network is downloaded. A perceptual (LPIPS-style)
  term is opt-in: ``VQVAEConfig(perceptual_weights=PATH)`` with a VGG16 state dict the user provides
  (torchvision's ``vgg16`` key names, ``features.N.weight``). The layers are averaged with equal
  weights (LPIPS' learned 1x1 weights would be another download).
- Decoding a latent (subgoal visualisation, spec section 6) does not clamp the latent to [-1, 1]
  (codebook vectors are not bounded, quirk Q16) and clamps the image to [0, 1] before any uint8 cast.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from hecrl_agents.encoders.image_batch import check_image_batch
from hecrl_agents.encoders.perceptual import PerceptualLoss


@dataclass
class VQVAEConfig:
    """VQ-VAE sizes and loss weights (defaults: the reference's, spec section 5.1)."""

    image_size: int = 128
    """Side of the square input image in pixels (a multiple of 2 ** (levels - 1))."""
    base_channels: int = 64
    """Width of the first level."""
    channel_mult: tuple[int, ...] = (1, 1, 2, 2, 4)
    """Width multiplier per level; one down-sampling between consecutive levels."""
    num_res_blocks: int = 2
    """Residual blocks per encoder level (the decoder has one more per level)."""
    attn_resolutions: tuple[int, ...] = (16,)
    """Feature-map sides at which residual blocks are followed by self-attention."""
    z_channels: int = 128
    """Width before the 1x1 quantisation convolution."""
    embed_dim: int = 16
    """Codebook vector size = latent channels."""
    codebook_size: int = 2048
    """Number of codebook vectors."""
    groups: int = 32
    """GroupNorm groups (every width must be divisible by it)."""
    beta: float = 0.25
    """Commitment weight of the VQ loss."""
    perceptual_weights: str | None = None
    """Path to a VGG16 state dict for the opt-in perceptual loss (None: L1 + VQ only)."""
    perceptual_weight: float = 1.0
    """Weight of the perceptual term when perceptual_weights is set."""

    def __post_init__(self):
        self.channel_mult = tuple(int(m) for m in self.channel_mult)
        self.attn_resolutions = tuple(int(r) for r in self.attn_resolutions)
        down = 2 ** (len(self.channel_mult) - 1)
        if self.image_size % down:
            raise ValueError(
                f"image_size={self.image_size} is not divisible by {down} "
                f"({len(self.channel_mult)} levels of channel_mult={self.channel_mult})"
            )
        widths = {self.base_channels * m for m in self.channel_mult} | {self.z_channels}
        bad = sorted(w for w in widths if w % self.groups)
        if bad:
            raise ValueError(
                f"widths {bad} are not divisible by groups={self.groups}; change groups or widths"
            )

    @property
    def latent_side(self) -> int:
        return self.image_size // 2 ** (len(self.channel_mult) - 1)

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return (self.embed_dim, self.latent_side, self.latent_side)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["channel_mult"] = list(self.channel_mult)
        out["attn_resolutions"] = list(self.attn_resolutions)
        return out

    @classmethod
    def from_dict(cls, mapping: dict) -> VQVAEConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(mapping) - known)
        if unknown:
            raise ValueError(f"unknown VQ-VAE config keys {unknown}; valid keys: {sorted(known)}")
        return cls(**mapping)


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(groups, channels, eps=1e-6, affine=True)


class ResnetBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, groups: int):
        super().__init__()
        self.norm1 = _norm(c_in, groups)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = _norm(c_out, groups)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.shortcut(x) + h


class AttnBlock(nn.Module):
    """Single-head self-attention over all positions of a feature map, with a residual."""

    def __init__(self, channels: int, groups: int):
        super().__init__()
        self.norm = _norm(channels, groups)
        self.qkv = nn.Conv2d(channels, 3 * channels, 1)  # q, k and v 1x1 convs in one matmul
        self.proj = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        q, k, v = self.qkv(self.norm(x)).reshape(n, 3, c, h * w).transpose(-1, -2).unbind(1)
        out = F.scaled_dot_product_attention(q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1)).squeeze(1)
        return x + self.proj(out.transpose(-1, -2).reshape(n, c, h, w))


class Downsample(nn.Module):
    """Zero-pad right and bottom by one, then a stride-2 3x3 convolution."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (0, 1, 0, 1)))


class Upsample(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


def _level(blocks: list[nn.Module], attn: list[nn.Module], resample: nn.Module | None) -> nn.Module:
    level = nn.Module()
    level.blocks = nn.ModuleList(blocks)
    level.attn = nn.ModuleList(attn)
    level.resample = resample if resample is not None else nn.Identity()
    return level


def _run_level(level: nn.Module, h: torch.Tensor) -> torch.Tensor:
    for i, block in enumerate(level.blocks):
        h = block(h)
        if len(level.attn):
            h = level.attn[i](h)
    return level.resample(h)


class Encoder(nn.Module):
    def __init__(self, cfg: VQVAEConfig):
        super().__init__()
        ch, g = cfg.base_channels, cfg.groups
        self.conv_in = nn.Conv2d(3, ch, 3, padding=1)
        levels, res, c_in = [], cfg.image_size, ch
        for i, mult in enumerate(cfg.channel_mult):
            c_out = ch * mult
            blocks = [ResnetBlock(c_in if j == 0 else c_out, c_out, g) for j in range(cfg.num_res_blocks)]
            attn = [AttnBlock(c_out, g) for _ in blocks] if res in cfg.attn_resolutions else []
            last = i == len(cfg.channel_mult) - 1
            levels.append(_level(blocks, attn, None if last else Downsample(c_out)))
            c_in = c_out
            res = res if last else res // 2
        self.levels = nn.ModuleList(levels)
        self.mid = nn.Sequential(ResnetBlock(c_in, c_in, g), AttnBlock(c_in, g), ResnetBlock(c_in, c_in, g))
        self.norm_out = _norm(c_in, g)
        self.conv_out = nn.Conv2d(c_in, cfg.z_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(x)
        for level in self.levels:
            h = _run_level(level, h)
        return self.conv_out(F.silu(self.norm_out(self.mid(h))))


class Decoder(nn.Module):
    def __init__(self, cfg: VQVAEConfig):
        super().__init__()
        ch, g = cfg.base_channels, cfg.groups
        c_in = ch * cfg.channel_mult[-1]
        res = cfg.latent_side
        self.conv_in = nn.Conv2d(cfg.z_channels, c_in, 3, padding=1)
        self.mid = nn.Sequential(ResnetBlock(c_in, c_in, g), AttnBlock(c_in, g), ResnetBlock(c_in, c_in, g))
        levels = []
        for i in reversed(range(len(cfg.channel_mult))):
            c_out = ch * cfg.channel_mult[i]
            blocks = [ResnetBlock(c_in if j == 0 else c_out, c_out, g) for j in range(cfg.num_res_blocks + 1)]
            attn = [AttnBlock(c_out, g) for _ in blocks] if res in cfg.attn_resolutions else []
            levels.append(_level(blocks, attn, Upsample(c_out) if i > 0 else None))
            c_in = c_out
            res = res * 2 if i > 0 else res
        self.levels = nn.ModuleList(levels)  # lowest resolution first
        self.norm_out = _norm(c_in, g)
        self.conv_out = nn.Conv2d(c_in, 3, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.mid(self.conv_in(z))
        for level in self.levels:
            h = _run_level(level, h)
        return self.conv_out(F.silu(self.norm_out(h)))


class VectorQuantizer(nn.Module):
    """Nearest-codebook quantisation with the straight-through gradient (spec section 5.4)."""

    def __init__(self, size: int, dim: int, beta: float):
        super().__init__()
        self.beta = beta
        self.codebook = nn.Embedding(size, dim)
        nn.init.uniform_(self.codebook.weight, -1.0 / size, 1.0 / size)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(quantised z with straight-through gradient, VQ loss, code indices (N, h, w))."""
        with torch.autocast(z.device.type, enabled=False):
            z = z.float()
            n, c, h, w = z.shape
            flat = z.permute(0, 2, 3, 1).reshape(-1, c)
            e = self.codebook.weight
            dist = (flat * flat).sum(1, keepdim=True) + (e * e).sum(1) - 2.0 * flat @ e.t()
            codes = dist.argmin(1)
            zq = e[codes].reshape(n, h, w, c).permute(0, 3, 1, 2)
            loss = self.beta * F.mse_loss(z, zq.detach()) + F.mse_loss(zq, z.detach())
            zq = z + (zq - z).detach()
        return zq, loss, codes.reshape(n, h, w)


class VQVAE(nn.Module):
    """Encoder, quantiser and decoder; images in [0, 1], latents flat channel-major (N, C*h*w)."""

    kind = "vqvae"

    def __init__(self, config: VQVAEConfig | None = None):
        super().__init__()
        self.config = cfg = config or VQVAEConfig()
        self.encoder = Encoder(cfg)
        self.quant_conv = nn.Conv2d(cfg.z_channels, cfg.embed_dim, 1)
        self.quantizer = VectorQuantizer(cfg.codebook_size, cfg.embed_dim, cfg.beta)
        self.post_quant_conv = nn.Conv2d(cfg.embed_dim, cfg.z_channels, 1)
        self.decoder = Decoder(cfg)
        self._perceptual = None  # never part of the state dict (load_encoder drops it for frozen use)
        if cfg.perceptual_weights is not None:
            self._perceptual = [PerceptualLoss(cfg.perceptual_weights)]  # a list hides it from .modules()

    @property
    def latent_dim(self) -> int:
        return math.prod(self.config.latent_shape)

    def _checked(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` as float32 after ``check_image_batch`` (the same contract as DLP's: float (N, 3, S, S)
        in [0, 1]; integer tensors are refused, other float dtypes cast as DLP does)."""
        check_image_batch(images, self.config.image_size, "VQ-VAE")
        return images.float()

    def quantize(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_q (N, C, h, w) with straight-through gradient, VQ loss)."""
        return self._quantize(self._checked(images))

    def _quantize(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.quant_conv(self.encoder(images * 2.0 - 1.0))
        zq, vq_loss, _ = self.quantizer(z)
        return zq, vq_loss

    def decode_grid(self, zq: torch.Tensor) -> torch.Tensor:
        """Decoder output in [-1, 1] units (not clamped), (N, 3, H, W)."""
        return self.decoder(self.post_quant_conv(zq))

    def loss(self, images: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """L1 reconstruction (in [-1, 1] units) + VQ loss (+ the opt-in perceptual term)."""
        images = self._checked(images)
        zq, vq_loss = self._quantize(images)
        recon = self.decode_grid(zq).float()
        target = images * 2.0 - 1.0
        l1 = (recon - target).abs().mean()
        total = l1 + vq_loss
        terms = {"l1": float(l1.detach()), "vq": float(vq_loss.detach())}
        if self._perceptual is not None:
            perceptual = self._perceptual[0].to(images.device)(recon, target)
            total = total + self.config.perceptual_weight * perceptual
            terms["perceptual"] = float(perceptual.detach())
        terms["loss"] = float(total.detach())
        return total, terms

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Quantised latents (N, embed_dim * h * w), channel-major, float32: exact codebook vectors."""
        images = self._checked(images)
        _, _, codes = self.quantizer(self.quant_conv(self.encoder(images * 2.0 - 1.0)))
        return self.quantizer.codebook.weight[codes].permute(0, 3, 1, 2).float().flatten(1)

    @torch.no_grad()
    def decode_latent(self, latents: torch.Tensor) -> torch.Tensor:
        """Images (N, 3, H, W) in [0, 1] from flat latents (N, embed_dim * h * w), not re-quantised."""
        shape = self.config.latent_shape
        if latents.ndim != 2 or latents.shape[1] != math.prod(shape):
            raise ValueError(
                f"latents of shape {tuple(latents.shape)}; expected (N, {math.prod(shape)}) "
                f"(flattened {shape}, as encode returns)"
            )
        x = self.decode_grid(latents.reshape(-1, *shape).to(self.post_quant_conv.weight.dtype))
        return ((x.float() + 1.0) / 2.0).clamp(0.0, 1.0)

    @torch.no_grad()
    def reconstruct(self, images: torch.Tensor) -> torch.Tensor:
        zq, _ = self.quantize(images)
        return ((self.decode_grid(zq).float() + 1.0) / 2.0).clamp(0.0, 1.0)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
