"""DLPv2's sizes, priors and training constants (``DLPConfig``), below both the model (dlp.py) and its
networks and renderer (dlp_render.py), which build from it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass
class DLPConfig:
    """DLPv2 sizes, priors and training constants; defaults = spec §2.1 / §3 for PPP-Cube (K = 20)."""

    image_size: int = 128
    """Input side in pixels (square RGB images)."""
    patch_size: int = 16
    """Prior patch side: (image_size / patch_size)^2 = 64 proposals, one per patch."""
    num_particles: int = 20
    """K, posterior particles kept of the proposals (20 PPP-Cube / Push-Tetris, 24 Scene)."""
    glimpse_size: int = 32
    """Side of glimpse crops and decoded patches in pixels; glimpse_size / image_size is anchor_s (0.25)."""
    feature_dim: int = 8
    """Visual feature dimension z_v per particle."""
    bg_feature_dim: int = 1
    """Background latent dimension z_bg."""
    prior_channels: tuple[int, int, int] = (16, 32, 64)
    """Channels of the prior patch CNN and of both glimpse CNNs."""
    bg_channels: tuple[int, int, int] = (32, 64, 128)
    """Channels of the background-encoder CNN."""
    glimpse_maps: int = 32
    """Heat-maps output by the glimpse CNNs (32 x 8 x 8 = 2048 inputs of the projection)."""
    projection_dim: int = 128
    """Width of the linear projection of the glimpse heat-maps."""
    hidden_dims: tuple[int, int] = (256, 128)
    """Glimpse-encoder MLP widths after the projection."""
    bg_hidden_dims: tuple[int, int] = (256, 128)
    """Background-encoder MLP widths."""
    decoder_hidden: int = 256
    """Hidden width of the particle decoder's MLP."""
    decoder_channels: tuple[int, int, int, int] = (32, 64, 64, 32)
    """Particle decoder: reshape channels, two upsampling blocks, last block."""
    bg_decoder_mlp: tuple[int, ...] = (64, 128, 256, 512)
    """Background decoder MLP widths before the K x (H/16)^2 output layer."""
    bg_decoder_channels: tuple[int, int, int] = (128, 64, 32)
    """Background decoder conv widths after the two K -> K blocks."""
    max_offset: float = 1.0
    """Offsets are tanh(.) * max_offset in normalised units."""
    kp_prior_std: float = 1.0
    """Std of the Chamfer-KL keypoint prior (sigma)."""
    offset_prior_std: float = 0.2
    """Std of the N(0, std^2) offset prior."""
    scale_prior: float = 0.1875
    """Prior mean box fraction (0.75 * anchor_s); the KL is on its logit."""
    scale_prior_std: float = 0.3
    """Std of the scale prior in logit space."""
    transparency_prior: tuple[float, float] = (0.1, 0.1)
    """Beta(a, b) prior of the transparency."""
    beta_rec: float = 1.0
    """Weight of the reconstruction loss."""
    beta_kl: float = 0.1
    """Weight of the KL sum."""
    kl_balance: float = 0.001
    """Extra weight of the feature and background KLs inside the KL sum."""
    noisy_scale_std: float = 0.3
    """Noisy stage: z_s = logit(anchor_s) + std * eps."""
    alpha_noise_std: float = 0.1
    """Noisy stage: alpha <- clamp(alpha + std * eps, 0, 1)."""
    alpha_noise_full_canvas: bool = True
    """Noisy stage alpha noise on every canvas pixel (reference) instead of only inside the boxes."""
    bg_mask_uses_scale: bool = False
    """Background-encoder mask boxes of the learned scale instead of fixed glimpse-size squares (Q6)."""
    lr: float = 2e-4
    """Adam learning rate."""
    adam_betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas."""
    adam_eps: float = 1e-4
    """Adam epsilon (large, as in the reference)."""
    lr_decay: float = 0.95
    """Learning rate factor after every epoch (StepLR, step 1)."""
    warmup_epochs: int = 1
    """Epochs of glimpse-only reconstruction with detached positions and scales."""
    noisy_epochs: int = 2
    """Epochs with noisy scales and alpha noise."""
    gn_groups: int = 4
    """GroupNorm groups (5 when a width is not divisible by 4)."""
    gn_eps: float = 1e-4
    """GroupNorm epsilon."""
    conv_init_std: float = 0.01
    """Conv weights ~ N(0, std^2) at initialisation."""
    precision: str = "float32"
    """float32, or bfloat16: autocast of the CNNs and MLPs (heads, rendering and losses stay float32)."""
    channels_last: bool = True
    """Run the CNNs in channels-last memory format (faster oneDNN convolutions; same results)."""
    chunk_size: int = 4
    """Images per internal chunk in encode: activations of a few images stay in cache (about 2x faster on
    a 2-core CPU than one batch of 32); the results do not depend on it."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError for sizes the architecture cannot build."""
        checks = {
            "image_size % patch_size == 0": self.image_size % self.patch_size == 0,
            "patch_size % 4 == 0 (two stride-2 convs)": self.patch_size % 4 == 0,
            "glimpse_size % 4 == 0": self.glimpse_size % 4 == 0,
            "image_size % 16 == 0 (background decoder)": self.image_size % 16 == 0,
            "glimpse_size < image_size": 0 < self.glimpse_size < self.image_size,
            "precision in (float32, bfloat16)": self.precision in ("float32", "bfloat16"),
            "chunk_size >= 1": self.chunk_size >= 1,
        }
        for rule, ok in checks.items():
            if not ok:
                raise ValueError(f"DLPConfig: need {rule}; got {self}")
        if not 1 <= self.num_particles <= self.num_proposals:
            raise ValueError(
                f"DLPConfig.num_particles = {self.num_particles}: expected 1..{self.num_proposals} "
                f"(the number of prior proposals (image_size / patch_size)^2)"
            )

    @property
    def num_proposals(self) -> int:
        """Prior proposals = posterior candidates (one per patch)."""
        return (self.image_size // self.patch_size) ** 2

    @property
    def anchor_scale(self) -> float:
        """Glimpse box as a fraction of the image side (anchor_s)."""
        return self.glimpse_size / self.image_size

    @property
    def entity_dim(self) -> int:
        """Length of one entity vector: 6 attributes + feature_dim."""
        return 6 + self.feature_dim

    def to_dict(self) -> dict:
        """JSON-ready dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> DLPConfig:
        """Inverse of to_dict; unknown keys are an error (a checkpoint of another model or version)."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise ValueError(f"DLPConfig.from_dict: unknown keys {unknown}; valid keys: {sorted(fields)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
