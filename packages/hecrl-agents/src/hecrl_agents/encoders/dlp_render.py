"""DLPv2 decoding side: spatial transformer, depth-weighted alpha compositing without per-particle image
copies, and the conv building blocks and decoders (shared with the encoders in dlp.py).

The reference copies the whole image once per particle before every crop and renders one full-size
canvas per particle (spec encoders.md §7.4). Here:

- crops sample the shared (N, C, H, W) image once with all particles' grids stacked along the grid's
  height, (N, P*g, g, 2): no replication;
- each decoded patch is sampled only inside a square pixel window of the canvas that covers its box,
  and the per-pixel sums the depth normalisation needs are accumulated with index_add into one padded
  canvas, then gathered back to the windows. Outside its box a particle's bilinear sample is exactly 0,
  so this equals the full-canvas computation (tests/test_dlp.py compares the two).

Positions are (y, x) in [-1, 1] with the align-corners convention (pixel p <-> -1 + 2p/(H-1));
grid_sample wants (x, y), which is why the last axis is flipped when grids are built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from hecrl_agents.encoders.dlp_config import DLPConfig

STN_EPS = 1e-9
"""Added to the box scale before dividing (the reference's inverse-affine guard)."""
DEPTH_EPS = 1e-5
"""Added to the per-pixel depth-weight sum before normalising (spec §2.10 step 4)."""


def glimpse_grid(centers: torch.Tensor, scales: torch.Tensor, size: int) -> torch.Tensor:
    """Sampling grid (N, P, size, size, 2) in grid_sample's (x, y) order for boxes centred at ``centers``
    (N, P, 2) of half-side ``scales`` (N, P, 2) in normalised units (spec §2.4)."""
    base = torch.linspace(-1.0, 1.0, size, device=centers.device, dtype=torch.float32)
    centers = centers.float()
    scales = scales.float()
    y = scales[..., 0, None, None] * base[:, None] + centers[..., 0, None, None]  # (N, P, size, 1)
    x = scales[..., 1, None, None] * base[None, :] + centers[..., 1, None, None]  # (N, P, 1, size)
    return torch.stack(torch.broadcast_tensors(x, y), dim=-1)


def crop_glimpses(
    images: torch.Tensor, centers: torch.Tensor, scales: torch.Tensor, size: int
) -> torch.Tensor:
    """Bilinear crops (N, P, C, size, size) of ``images`` (N, C, H, W) from one grid_sample call on the
    shared image (zero padding outside, align_corners=True)."""
    n, p = centers.shape[:2]
    grid = glimpse_grid(centers, scales, size).reshape(n, p * size, size, 2)
    out = F.grid_sample(images.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.view(n, images.shape[1], p, size, size).transpose(1, 2)


def box_masks(
    centers: torch.Tensor, weights: torch.Tensor, sides: torch.Tensor, image_size: int
) -> torch.Tensor:
    """Background-encoder mask (N, 1, H, W) = 1 - clamp(sum_i w_i * square_i, 0, 1) (spec §2.8).

    Box i covers round(sides_i) pixels per axis (sides (N, K, 2) in pixels) starting at
    round(c - side/2), c = its centre in pixels: a nearest-pixel placement that always covers exactly
    round(side) pixels. Built as an outer product of row and column indicators, so it costs O(K (H + W))
    per image instead of K canvases.
    """
    pix = torch.arange(image_size, device=centers.device, dtype=torch.float32)
    center_px = (centers.float() + 1.0) * 0.5 * (image_size - 1)  # (N, K, 2)
    sides = torch.round(sides.float())
    start = torch.round(center_px - sides / 2.0)
    inside = (pix >= start[..., None]) & (pix < (start + sides)[..., None])  # (N, K, 2, H)
    rows = inside[:, :, 0].float() * weights.float()[..., None]
    cols = inside[:, :, 1].float()
    cover = torch.einsum("nkh,nkw->nhw", rows, cols)
    return (1.0 - cover.clamp(0.0, 1.0)).unsqueeze(1)


@dataclass
class Windows:
    """Where each particle's window lies in the padded canvas."""

    size: int
    """Window side in pixels (the whole canvas when ``full``)."""
    pad: int
    """Padding on every side of the accumulation canvas, so no window leaves it."""
    origin: torch.Tensor
    """(N, K, 2) integer top-left pixel (y, x) of each window in canvas coordinates (may be negative)."""
    full: bool
    """True when every window is the whole canvas (large boxes, or noise that reaches every pixel)."""


def window_size(scales: torch.Tensor, patch_size: int, image_size: int) -> int:
    """Smallest square window (pixels) that holds the bilinear support of every box.

    A patch pixel index j = (u + 1)/2 (g - 1) contributes while j is in (-1, g), i.e. |u| < 1 + 2/(g-1);
    in canvas pixels that is a half-side of s (1 + 2/(g-1)) (H - 1)/2 around the centre; +2 covers the
    floor at the low end and the open upper end. Rounded up to a multiple of 4 to limit distinct shapes.
    """
    half = scales.detach().float().max().item() * (1.0 + 2.0 / (patch_size - 1)) * (image_size - 1) / 2.0
    if not math.isfinite(half):
        return image_size
    size = int(math.ceil(2.0 * half)) + 2
    return min(image_size, 4 * math.ceil(size / 4))


def make_windows(
    centers: torch.Tensor, scales: torch.Tensor, patch_size: int, image_size: int, full: bool
) -> Windows:
    """Windows centred on the boxes; the whole canvas when ``full`` or when a box is too large."""
    size = image_size if full else window_size(scales, patch_size, image_size)
    if size >= image_size:
        origin = torch.zeros(centers.shape[:2] + (2,), dtype=torch.long, device=centers.device)
        return Windows(image_size, 0, origin, True)
    with torch.no_grad():
        center_px = (centers.detach().float() + 1.0) * 0.5 * (image_size - 1)
        center_px = torch.nan_to_num(center_px, nan=0.0, posinf=2.0 * image_size, neginf=-2.0 * image_size)
        origin = torch.floor(center_px - size / 2.0).clamp(-size, image_size).long()
    return Windows(size, size, origin, False)


def _normalised(pix: torch.Tensor, image_size: int) -> torch.Tensor:
    """Normalised coordinate of integer pixel indices, from the same linspace affine_grid uses (so the
    windows sample exactly where a full-canvas affine_grid would); pixels off the canvas (only ever
    cropped away) get the formula."""
    table = torch.linspace(-1.0, 1.0, image_size, device=pix.device)
    on_canvas = (pix >= 0) & (pix < image_size)
    formula = pix.float() * (2.0 / (image_size - 1)) - 1.0
    return torch.where(on_canvas, table[pix.clamp(0, image_size - 1)], formula)


def place_patches(
    patches: torch.Tensor, centers: torch.Tensor, scales: torch.Tensor, image_size: int, windows: Windows
) -> torch.Tensor:
    """Inverse spatial transformer restricted to the windows: (N, K, C, S, S) samples of each patch
    (N, K, C, g, g) at the window pixels, canvas (y, x) -> patch ((y - t_y)/s_y, (x - t_x)/s_x)."""
    n, k, c, g, _ = patches.shape
    s = windows.size
    step = torch.arange(s, device=patches.device)
    pix = windows.origin[..., None] + step.long()  # (N, K, 2, S) canvas pixel indices
    norm = _normalised(pix, image_size)
    inv = 1.0 / (scales.float()[..., None] + STN_EPS)
    u = norm * inv - centers.float()[..., None] * inv  # (N, K, 2, S); the reference's affine form
    gy = u[:, :, 0, :, None].expand(n, k, s, s)
    gx = u[:, :, 1, None, :].expand(n, k, s, s)
    grid = torch.stack((gx, gy), dim=-1).reshape(n * k, s, s, 2)
    out = F.grid_sample(
        patches.float().reshape(n * k, c, g, g),
        grid,
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    return out.view(n, k, c, s, s).clamp(0.0, 1.0)


def _flat_index(windows: Windows, n: int, image_size: int) -> torch.Tensor:
    """(N*K*S*S,) row of each window pixel in the flattened padded canvas (N, Hp, Wp)."""
    s, pad = windows.size, windows.pad
    side = image_size + 2 * pad
    step = torch.arange(s, device=windows.origin.device)
    rows = windows.origin[..., 0, None] + pad + step  # (N, K, S)
    cols = windows.origin[..., 1, None] + pad + step
    batch = torch.arange(n, device=rows.device).view(n, 1, 1, 1) * side * side
    return (batch + rows[..., :, None] * side + cols[..., None, :]).reshape(-1)


def _sum_over_particles(
    values: torch.Tensor, windows: Windows, index: torch.Tensor | None, image_size: int
) -> torch.Tensor:
    """Per-pixel sum over particles of windowed values (N, K, S, S, C) -> canvas (N, H, W, C)."""
    n, c = values.shape[0], values.shape[-1]
    if windows.full:
        return values.sum(1)
    side = image_size + 2 * windows.pad
    canvas = values.new_zeros(n * side * side, c).index_add(0, index, values.reshape(-1, c))
    canvas = canvas.view(n, side, side, c)
    return canvas[:, windows.pad : windows.pad + image_size, windows.pad : windows.pad + image_size]


def _gather_to_windows(
    canvas_sum: torch.Tensor, windows: Windows, index: torch.Tensor | None, shape
) -> torch.Tensor:
    """Canvas (N, H, W) values read back at every window pixel -> (N, K, S, S)."""
    if windows.full:
        return canvas_sum.unsqueeze(1).expand(shape)
    pad = windows.pad
    padded = F.pad(canvas_sum, (pad, pad, pad, pad))
    return padded.reshape(-1).index_select(0, index).view(shape)


@dataclass
class Composite:
    """Result of compositing the particles (before the background is added)."""

    foreground: torch.Tensor
    """(N, 3, H, W) sum_i wbar_i alpha~_i c_i."""
    bg_weight: torch.Tensor
    """(N, 1, H, W) M_bg = 1 - sum_i wbar_i alpha~_i."""


def composite(
    patches: torch.Tensor,
    centers: torch.Tensor,
    scales: torch.Tensor,
    depth: torch.Tensor,
    transparency: torch.Tensor,
    image_size: int,
    *,
    alpha_noise_std: float = 0.0,
    noise_full_canvas: bool = True,
    full_canvas: bool = False,
    generator: torch.Generator | None = None,
) -> Composite:
    """Depth-weighted alpha compositing of decoded patches (spec §2.10), windowed.

    patches (N, K, 4, g, g) = (alpha, R, G, B) in [0, 1]; centers (N, K, 2) = z_p; scales (N, K, 2) =
    sigmoid(z_s); depth (N, K) = z_d; transparency (N, K) = z_t. ``alpha_noise_std`` > 0 adds
    clamp(alpha + std*eps, 0, 1) noise (the noisy stage); with ``noise_full_canvas`` the noise covers every
    canvas pixel as in the reference (which forces full-size windows), otherwise only the windows.
    """
    n, k, _, g, _ = patches.shape
    full = full_canvas or (alpha_noise_std > 0 and noise_full_canvas)
    windows = make_windows(centers, scales, g, image_size, full)
    placed = place_patches(patches, centers, scales, image_size, windows)  # (N, K, 4, S, S)
    alpha, color = placed[:, :, 0], placed[:, :, 1:]
    if alpha_noise_std > 0:
        noise = torch.randn(alpha.shape, generator=generator, device=alpha.device, dtype=alpha.dtype)
        alpha = (alpha + alpha_noise_std * noise).clamp(0.0, 1.0)
    gated = transparency.float()[:, :, None, None] * alpha
    weight = gated * torch.sigmoid(-depth.float())[:, :, None, None]
    index = None if windows.full else _flat_index(windows, n, image_size)
    total = _sum_over_particles(weight.unsqueeze(-1), windows, index, image_size)[..., 0]  # (N, H, W)
    share = weight / (_gather_to_windows(total, windows, index, weight.shape) + DEPTH_EPS)
    mask = share * gated  # A_i, (N, K, S, S)
    values = torch.cat((mask.unsqueeze(2) * color, mask.unsqueeze(2)), dim=2)  # (N, K, 4, S, S)
    summed = _sum_over_particles(values.permute(0, 1, 3, 4, 2), windows, index, image_size)
    summed = summed.permute(0, 3, 1, 2)  # (N, 4, H, W)
    return Composite(foreground=summed[:, :3], bg_weight=1.0 - summed[:, 3:])


# ---------------------------------------------------------------------------- building blocks, decoders


def conv_block(
    c_in: int, c_out: int, k: int, stride: int, cfg: DLPConfig, *, norm=True, up=False
) -> nn.Module:
    """Replicate-padded conv (no bias) -> GroupNorm -> ReLU [-> x2 bilinear upsampling] (spec §2.2)."""
    layers: list[nn.Module] = [
        nn.Conv2d(c_in, c_out, k, stride, padding=k // 2, padding_mode="replicate", bias=False)
    ]
    if norm:
        layers.append(nn.GroupNorm(cfg.gn_groups if c_out % cfg.gn_groups == 0 else 5, c_out, eps=cfg.gn_eps))
    layers.append(nn.ReLU(inplace=True))
    if up:
        layers.append(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))
    return nn.Sequential(*layers)


def keypoint_cnn(c_in: int, channels, k0: int, maps: int, cfg: DLPConfig) -> nn.Sequential:
    """KeyPointCNN: two stride-1 blocks, then (stride 2, stride 1) per width; 1x1 heat-map head."""
    c0, c1, c2 = channels
    layers = [conv_block(c_in, c0, k0, 1, cfg), conv_block(c0, c0, 3, 1, cfg)]
    prev = c0
    for c in (c1, c2):
        layers += [conv_block(prev, c, 3, 2, cfg), conv_block(c, c, 3, 1, cfg)]
        prev = c
    layers.append(nn.Conv2d(prev, maps, 1))
    return nn.Sequential(*layers)


def mlp(widths, *, last_relu: bool) -> nn.Sequential:
    """Linear layers with ReLU between them (and after the last when ``last_relu``)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if last_relu or i < len(widths) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class ParticleDecoder(nn.Module):
    """z_v (B, F) -> (B, 4, g, g) = (alpha, R, G, B) in [0, 1] (spec §2.9)."""

    def __init__(self, cfg: DLPConfig):
        super().__init__()
        c0, c1, c2, c3 = cfg.decoder_channels
        self.side = cfg.glimpse_size // 4
        self.c0 = c0
        self.mlp = mlp((cfg.feature_dim, cfg.decoder_hidden, c0 * self.side**2), last_relu=True)
        self.cnn = nn.Sequential(
            conv_block(c0, c1, 3, 1, cfg, up=True),
            conv_block(c1, c2, 3, 1, cfg, up=True),
            conv_block(c2, c3, 3, 1, cfg),
            nn.Conv2d(c3, 4, 1),
        )


class BackgroundDecoder(nn.Module):
    """z_bg (N, Fbg) -> (N, 3, H, W) in [0, 1] (spec §2.9); K wide (Q7)."""

    def __init__(self, cfg: DLPConfig):
        super().__init__()
        k = cfg.num_particles
        self.side, self.k = cfg.image_size // 16, k
        self.mlp = mlp((cfg.bg_feature_dim, *cfg.bg_decoder_mlp, k * self.side**2), last_relu=True)
        c1, c2, c3 = cfg.bg_decoder_channels
        self.cnn = nn.Sequential(
            conv_block(k, k, 3, 1, cfg, up=True),
            conv_block(k, k, 3, 1, cfg, up=True),
            conv_block(k, c1, 3, 1, cfg, norm=False, up=True),
            conv_block(c1, c2, 3, 1, cfg, up=True),
            conv_block(c2, c3, 3, 1, cfg),
            nn.Conv2d(c3, 3, 1),
        )
