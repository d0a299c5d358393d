"""DLPv2 image encoder ("ObjectDLP"): an image -> K latent particles + a background latent, and back.

Implements spec encoders.md §2-§4 and §6 (the HECRL release's DLPv2, K = 20 or 24 particles per 128 x 128
view). Pipeline: 64 patch-wise prior proposals (spatial softmax) -> two-pass attribute encoder on glimpses
-> selection of K of the 64 candidates -> visual-feature encoder on the K glimpses -> background encoder
on the masked image; decoding: per-particle glimpse decoder, background decoder, depth-weighted alpha
compositing (dlp_render.py). Losses in dlp_losses.py, the config in dlp_config.py. Crops and compositing
never copy the image per particle (dlp_render.py says how), and ``precision="bfloat16"`` runs the CNNs and
MLPs under autocast.
Training: ``loss`` (one pass; the caller backpropagates, and hecrl-train encoder accumulates it over
micro-batches); RL: ``encode`` -> (N, K, 14), ``chunk_size`` images at a time.

Quirk decisions (spec §8; docs/dlp.md has the reasons):

- Q1 all 64 proposals are the posterior candidates and the Chamfer-KL prior set (HECRL, not ECRL's 32).
- Q2 the selection score is the reference's mix var_y + var_x + cov + logvar_off,y + logvar_off,x.
- Q3 the prior's (var_y, var_x, cov) is kept as (N, 64, 3) throughout (the reshape quirk has no effect).
- Q4 Chamfer-KL with posterior log-variance 0 and prior std 1 (config ``kp_prior_std``), all 64 anchors.
- Q5 replicate padding in every conv, the particle decoder included (what the reference really runs).
- Q6 the background-encoder mask uses fixed 32-px squares (switch: ``bg_mask_uses_scale``).
- Q7 background networks are K wide; an inference-time K override changes only the foreground.
- Q8 warm-up keeps every KL term; Adam eps 1e-4, x0.95 per epoch (``make_optimizer``, ``stage_flags``).
- Alpha noise of the noisy stage covers the whole canvas as in the reference (switch:
  ``alpha_noise_full_canvas``; False keeps it inside the boxes and keeps the windowed renderer).
- Warm-up detaches the proposals used as anchors (the prior CNN gets no gradient in epoch 0), z_p and z_s.
- Attribute glimpses are cut at detached locations (both passes); the feature glimpses at
  (z_p, sigmoid(z_s)) pass gradients to position and scale.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import nn

from hecrl_agents.encoders.dlp_config import DLPConfig
from hecrl_agents.encoders.dlp_losses import (
    beta_kl,
    beta_mean,
    beta_rsample,
    chamfer_kl,
    gaussian_kl_per_image,
)
from hecrl_agents.encoders.dlp_render import (
    BackgroundDecoder,
    ParticleDecoder,
    box_masks,
    composite,
    crop_glimpses,
    keypoint_cnn,
    mlp,
)
from hecrl_agents.encoders.image_batch import check_image_batch

ENTITY_DIM = 14
"""Per-particle entity vector (spec §4.2): position (y, x), scale logits (y, x), depth, transparency,
8 visual features."""


DLP_PRESETS = {"ppp-cube": 20, "push-tetris": 20, "scene": 24}
"""K per environment family (spec §2.1)."""


def dlp_preset(env: str, **overrides) -> DLPConfig:
    """The paper's DLP config for an env family (ppp-cube, stack-cube, push-tetris, scene)."""
    family = "ppp-cube" if env == "stack-cube" else env
    if family not in DLP_PRESETS:
        raise ValueError(f"dlp_preset: unknown env family {env!r}; expected one of {sorted(DLP_PRESETS)}")
    return DLPConfig(num_particles=DLP_PRESETS[family], **overrides)


def stage_flags(epoch: int, config: DLPConfig) -> tuple[bool, bool]:
    """(warmup, noisy) for a 0-based epoch (spec §3.5)."""
    return epoch < config.warmup_epochs, epoch < config.noisy_epochs


def make_optimizer(model: nn.Module, config: DLPConfig):
    """Adam (lr 2e-4, eps 1e-4) over all modules and the x0.95-per-epoch StepLR (spec §3.6)."""
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, betas=config.adam_betas, eps=config.adam_eps)
    return opt, torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=config.lr_decay)


# ------------------------------------------------------------------------------------------ encoders


class GlimpseEncoder(nn.Module):
    """Glimpse -> heat-map CNN -> projection -> MLP trunk; the float32 head is applied by the caller."""

    def __init__(self, cfg: DLPConfig, out_dim: int):
        super().__init__()
        side = cfg.glimpse_size // 4
        self.cnn = keypoint_cnn(3, cfg.prior_channels, 3, cfg.glimpse_maps, cfg)
        self.trunk = nn.Sequential(
            nn.Linear(cfg.glimpse_maps * side * side, cfg.projection_dim),
            mlp((cfg.projection_dim, *cfg.hidden_dims), last_relu=True),
        )
        self.head = nn.Linear(cfg.hidden_dims[-1], out_dim)


# ------------------------------------------------------------------------------------------------ model


@dataclass
class DLPOutput:
    """Everything one forward pass produces (N images, P = 64 candidates, K selected particles)."""

    proposals: torch.Tensor
    """(N, P, 2) prior keypoints p_j (y, x)."""
    proposal_var: torch.Tensor
    """(N, P, 3) (var_y, var_x, cov) of the prior spatial softmax, patch-local units."""
    anchors: torch.Tensor
    """(N, P, 2) refined anchors t1 = p + first-pass offset (Chamfer-KL posterior)."""
    indices: torch.Tensor
    """(N, K) candidate index of each selected particle, most confident first."""
    mu_p: torch.Tensor
    """(N, K, 2) posterior position mean t1 + offset."""
    offset_mu: torch.Tensor
    """(N, K, 2) second-pass offset mean."""
    offset_logvar: torch.Tensor
    """(N, K, 2) offset (= position) log-variance."""
    z_p: torch.Tensor
    """(N, K, 2) position used for rendering (sample or mean)."""
    mu_s: torch.Tensor
    """(N, K, 2) scale logit mean."""
    logvar_s: torch.Tensor
    """(N, K, 2) scale logit log-variance."""
    z_s: torch.Tensor
    """(N, K, 2) scale logit used for rendering."""
    mu_d: torch.Tensor
    """(N, K) depth mean."""
    logvar_d: torch.Tensor
    """(N, K) depth log-variance."""
    z_d: torch.Tensor
    """(N, K) depth used for rendering."""
    alpha_a: torch.Tensor
    """(N, K) Beta concentration a of the transparency."""
    alpha_b: torch.Tensor
    """(N, K) Beta concentration b."""
    z_t: torch.Tensor
    """(N, K) transparency used for rendering (sample or Beta mean)."""
    mu_v: torch.Tensor
    """(N, K, F) visual feature mean."""
    logvar_v: torch.Tensor
    """(N, K, F) visual feature log-variance."""
    z_v: torch.Tensor
    """(N, K, F) visual features used for decoding."""
    glimpses: torch.Tensor
    """(N, K, 3, g, g) feature-encoder glimpses (warm-up targets)."""
    mu_bg: torch.Tensor | None = None
    """(N, Fbg) background latent mean (None when the background was not run)."""
    logvar_bg: torch.Tensor | None = None
    """(N, Fbg) background latent log-variance."""
    z_bg: torch.Tensor | None = None
    """(N, Fbg) background latent used for decoding."""
    decoded: torch.Tensor | None = None
    """(N, K, 4, g, g) decoded patches (alpha, RGB) before placement."""
    background: torch.Tensor | None = None
    """(N, 3, H, W) background decoder output B."""
    foreground: torch.Tensor | None = None
    """(N, 3, H, W) composited particles F."""
    bg_weight: torch.Tensor | None = None
    """(N, 1, H, W) M_bg."""
    reconstruction: torch.Tensor | None = None
    """(N, 3, H, W) M_bg * B + F (None when rendering was skipped)."""

    def entities(self) -> torch.Tensor:
        """(N, K, 6 + F) deterministic entity vectors in spec §4.2 order."""
        t_mean = beta_mean(self.alpha_a, self.alpha_b)
        cols = (self.mu_p, self.mu_s, self.mu_d[..., None], t_mean[..., None], self.mu_v)
        return torch.cat([c.float() for c in cols], dim=-1)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (N, P, ...) -> (N, K, ...) at idx (N, K)."""
    view = idx.view(*idx.shape, *([1] * (x.dim() - 2))).expand(*idx.shape, *x.shape[2:])
    return torch.gather(x, 1, view)


def _sample(mu, logvar, stochastic: bool, generator) -> torch.Tensor:
    """mu + e^{logvar/2} eps when stochastic, else mu."""
    if not stochastic:
        return mu
    eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
    return mu + torch.exp(0.5 * logvar) * eps


def _beta_params(raw: torch.Tensor) -> torch.Tensor:
    """(log a, log b) -> (a, b): exp, NaN -> 0.01, at least 1e-5 (the reference's guards)."""
    return torch.nan_to_num(raw.exp(), nan=0.01).clamp_min(1e-5)


class DLP(nn.Module):
    """DLPv2 (foreground particles + background); see the module docstring."""

    kind = "dlp"

    def __init__(self, config: DLPConfig):
        super().__init__()
        config.validate()
        self.config = config
        cfg = config
        self.prior = keypoint_cnn(3, cfg.prior_channels, 3, 1, cfg)
        self.attr_encoder = GlimpseEncoder(cfg, 12)  # pos (mu, lv) x 2, scale mu x2 + lv x2, log a/b, depth
        self.feature_encoder = GlimpseEncoder(cfg, 2 * cfg.feature_dim)
        self.bg_cnn = keypoint_cnn(3, cfg.bg_channels, 7, cfg.num_particles, cfg)
        flat = cfg.num_particles * (cfg.image_size // 4) ** 2
        self.bg_mlp = mlp((flat, *cfg.bg_hidden_dims, 2 * cfg.bg_feature_dim), last_relu=False)
        self.particle_decoder = ParticleDecoder(cfg)
        self.bg_decoder = BackgroundDecoder(cfg)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Conv weights ~ N(0, 0.01^2), conv biases 0; GroupNorm and Linear keep PyTorch's defaults."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, 0.0, self.config.conv_init_std)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        if self.config.channels_last:
            self.to(memory_format=torch.channels_last)

    # ----------------------------------------------------------------------------------- input checks

    def check_images(self, images) -> None:
        """Raise where bad images enter: type, rank, channel order, size, dtype (``check_image_batch``)."""
        check_image_batch(images, self.config.image_size, "DLP")

    # ------------------------------------------------------------------------------------- numerics

    def _autocast(self, device: torch.device):
        """bfloat16 autocast when configured; otherwise the caller's autocast state is left alone."""
        if self.config.precision == "bfloat16":
            return torch.autocast(device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _cnn(self, net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        """Run a CNN on (B, C, H, W) in the configured memory format."""
        if self.config.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return net(x)

    @staticmethod
    def _head(head: nn.Linear, x: torch.Tensor) -> torch.Tensor:
        """Output layer in float32 even under autocast: positions need more than bf16's 8 bits."""
        with torch.autocast(x.device.type, enabled=False):
            return head(x.float())

    def _glimpse_features(self, enc: GlimpseEncoder, glimpses: torch.Tensor) -> torch.Tensor:
        """(N, P, 3, g, g) -> head outputs (N, P, out)."""
        n, p = glimpses.shape[:2]
        maps = self._cnn(enc.cnn, glimpses.reshape(n * p, *glimpses.shape[2:]))
        return self._head(enc.head, enc.trunk(maps.flatten(1))).view(n, p, -1)

    # ------------------------------------------------------------------------------------ posterior

    def proposals(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Patch-wise spatial softmax (spec §2.3): positions (N, P, 2) and (var_y, var_x, cov) (N, P, 3)."""
        cfg = self.config
        n, ps, grid = images.shape[0], cfg.patch_size, cfg.image_size // cfg.patch_size
        patches = (
            images.view(n, 3, grid, ps, grid, ps)
            .permute(0, 2, 4, 1, 3, 5)
            .reshape(n * grid * grid, 3, ps, ps)
        )
        logits = self._cnn(self.prior, patches).float().flatten(1)  # (N*P, m*m)
        m = ps // 4
        prob = torch.softmax(logits, dim=1).view(n, grid * grid, m, m)
        g = torch.linspace(-1.0, 1.0, m, device=images.device)
        py, px = prob.sum(3), prob.sum(2)  # marginals over rows / columns
        uy, ux = (py * g).sum(-1), (px * g).sum(-1)
        var_y = ((py * g**2).sum(-1) - uy**2).clamp_min(1e-6)
        var_x = ((px * g**2).sum(-1) - ux**2).clamp_min(1e-6)
        cov = (prob * g[:, None] * g[None, :]).sum((-2, -1)) - uy * ux
        origin = torch.arange(grid, device=images.device, dtype=torch.float32) * ps
        oy = origin.repeat_interleave(grid)  # patch k = r * grid + c has top-left (ps r, ps c)
        ox = origin.repeat(grid)
        scale = 2.0 / (cfg.image_size - 1)
        pos_y = ((uy + 1) * 0.5 * (ps - 1) + oy) * scale - 1.0
        pos_x = ((ux + 1) * 0.5 * (ps - 1) + ox) * scale - 1.0
        return torch.stack((pos_y, pos_x), -1), torch.stack((var_y, var_x, cov), -1)

    def _attributes(self, images: torch.Tensor, centers: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
        """Attribute-encoder head outputs (N, P, 12) for glimpses at detached centers / scales."""
        glimpses = crop_glimpses(images, centers.detach(), scales.detach(), self.config.glimpse_size)
        return self._glimpse_features(self.attr_encoder, glimpses)

    def _posterior(self, images, *, stochastic, warmup, noisy, generator, num_particles) -> DLPOutput:
        """Proposals, two attribute passes, selection, sampling, feature encoder (spec §2.3-§2.7)."""
        cfg = self.config
        proposals, prop_var = self.proposals(images)
        t0 = proposals.detach() if warmup else proposals
        first = self._attributes(images, t0, torch.full_like(t0, cfg.anchor_scale))
        t1 = t0 + torch.tanh(first[..., 0:4:2]) * cfg.max_offset
        h = self._attributes(images, t1, torch.sigmoid(first[..., 4:6]))
        off_mu, off_lv = torch.tanh(h[..., 0:4:2]) * cfg.max_offset, h[..., 1:4:2]
        score = (prop_var.sum(-1) + off_lv.sum(-1)).detach()
        idx = torch.topk(score, num_particles, dim=1, largest=False, sorted=True).indices
        off_mu, off_lv, t1_sel, h = (
            _gather(off_mu, idx),
            _gather(off_lv, idx),
            _gather(t1, idx),
            _gather(h, idx),
        )
        mu_p, mu_s, lv_s = t1_sel + off_mu, h[..., 4:6], h[..., 6:8]
        ab = _beta_params(h[..., 8:10])
        mu_d, lv_d = h[..., 10], h[..., 11]
        z_p = _sample(mu_p, off_lv, stochastic, generator)
        if noisy:
            base = math.log(cfg.anchor_scale / (1.0 - cfg.anchor_scale))
            z_s = _sample(
                torch.full_like(mu_s, base),
                torch.full_like(mu_s, 2 * math.log(cfg.noisy_scale_std)),
                True,
                generator,
            )
        else:
            z_s = _sample(mu_s, lv_s, stochastic, generator)
        if warmup:
            z_p, z_s = z_p.detach(), z_s.detach()
        z_d = _sample(mu_d, lv_d, stochastic, generator)
        a, b = ab[..., 0], ab[..., 1]
        z_t = beta_rsample(a, b, generator) if stochastic else beta_mean(a, b)
        glimpses = crop_glimpses(images, z_p, torch.sigmoid(z_s), cfg.glimpse_size)
        feat = self._glimpse_features(self.feature_encoder, glimpses)
        mu_v, lv_v = feat[..., : cfg.feature_dim], feat[..., cfg.feature_dim :]
        z_v = _sample(mu_v, lv_v, stochastic, generator)
        return DLPOutput(
            proposals=proposals, proposal_var=prop_var, anchors=t1, indices=idx, mu_p=mu_p,
            offset_mu=off_mu, offset_logvar=off_lv, z_p=z_p, mu_s=mu_s, logvar_s=lv_s, z_s=z_s,
            mu_d=mu_d, logvar_d=lv_d, z_d=z_d, alpha_a=a, alpha_b=b, z_t=z_t,
            mu_v=mu_v, logvar_v=lv_v, z_v=z_v, glimpses=glimpses,
        )  # fmt: skip

    def _background_posterior(self, images, out: DLPOutput, stochastic: bool, generator) -> None:
        """Masked image -> background latent (spec §2.8); fills out.mu_bg / logvar_bg / z_bg."""
        cfg = self.config
        if cfg.bg_mask_uses_scale:
            sides = torch.sigmoid(out.z_s.detach()) * (cfg.image_size - 1)
        else:
            sides = torch.full_like(out.z_p, float(round(cfg.anchor_scale * (cfg.image_size - 1))))
        mask = box_masks(out.z_p.detach(), out.z_t.detach(), sides, cfg.image_size)
        maps = self._cnn(self.bg_cnn, images * mask)
        h = self.bg_mlp[:-1](maps.flatten(1))
        stats = self._head(self.bg_mlp[-1], h)
        out.mu_bg, out.logvar_bg = stats[:, : cfg.bg_feature_dim], stats[:, cfg.bg_feature_dim :]
        out.z_bg = _sample(out.mu_bg, out.logvar_bg, stochastic, generator)

    # ------------------------------------------------------------------------------------- decoders

    def _decode_patches(self, z_v: torch.Tensor) -> torch.Tensor:
        """(N, K, F) -> (N, K, 4, g, g) float32 patches."""
        n, k = z_v.shape[:2]
        dec = self.particle_decoder
        h = dec.mlp(z_v.reshape(n * k, -1)).view(n * k, dec.c0, dec.side, dec.side)
        out = torch.sigmoid(self._cnn(dec.cnn, h).float())
        return out.reshape(n, k, 4, *out.shape[-2:])

    def _decode_background(self, z_bg: torch.Tensor) -> torch.Tensor:
        """(N, Fbg) -> (N, 3, H, W) float32."""
        dec = self.bg_decoder
        h = dec.mlp(z_bg).view(z_bg.shape[0], dec.k, dec.side, dec.side)
        return torch.sigmoid(self._cnn(dec.cnn, h).float()).contiguous()

    def _render(self, out: DLPOutput, *, noisy: bool, generator) -> None:
        """Decode both branches and composite (spec §2.9-§2.10); fills the image fields of ``out``."""
        cfg = self.config
        out.decoded = self._decode_patches(out.z_v)
        out.background = self._decode_background(out.z_bg)
        comp = composite(
            out.decoded, out.z_p, torch.sigmoid(out.z_s.float()), out.z_d, out.z_t, cfg.image_size,
            alpha_noise_std=cfg.alpha_noise_std if noisy else 0.0,
            noise_full_canvas=cfg.alpha_noise_full_canvas, generator=generator,
        )  # fmt: skip
        out.foreground, out.bg_weight = comp.foreground, comp.bg_weight
        out.reconstruction = comp.bg_weight * out.background + comp.foreground

    def _run(
        self, images, *, deterministic, warmup, noisy, generator, render, num_particles=None
    ) -> DLPOutput:
        self.check_images(images)
        if deterministic and (warmup or noisy):
            raise ValueError(
                "DLP: deterministic=True cannot be combined with warmup or noisy (training stages)"
            )
        k = self.config.num_particles if num_particles is None else num_particles
        if not 1 <= k <= self.config.num_proposals:
            raise ValueError(f"DLP: num_particles = {k}; expected 1..{self.config.num_proposals}")
        images = images.float()
        with self._autocast(images.device):
            out = self._posterior(
                images,
                stochastic=not deterministic,
                warmup=warmup,
                noisy=noisy,
                generator=generator,
                num_particles=k,
            )
            self._background_posterior(images, out, not deterministic, generator)
            if render:
                out.decoded = self._decode_patches(out.z_v)
                if warmup:
                    return out
                self._render(out, noisy=noisy, generator=generator)
        return out

    # ----------------------------------------------------------------------------------- public API

    def forward(
        self, images, *, deterministic=False, warmup=False, noisy=False, generator=None, num_particles=None
    ) -> DLPOutput:
        """Full pass on float images (N, 3, H, W) in [0, 1]: particles, background, reconstruction.

        deterministic: means instead of samples (RL encoding). warmup / noisy: the training stages of
        spec §3.5. generator: the torch.Generator of every noise draw. num_particles: inference-time K.
        """
        return self._run(
            images, deterministic=deterministic, warmup=warmup, noisy=noisy, generator=generator,
            render=True, num_particles=num_particles,
        )  # fmt: skip

    def loss(
        self, images, *, warmup=False, noisy=False, generator=None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Training objective (spec §3.4) on a stochastic pass, and its terms as floats for logging."""
        out = self._run(
            images, deterministic=False, warmup=warmup, noisy=noisy, generator=generator, render=True
        )
        return self._objective(images.float(), out, warmup)

    def _objective(self, images: torch.Tensor, out: DLPOutput, warmup: bool):
        """Reconstruction + weighted KL terms of one pass (spec §3.1-§3.4): (loss, logged floats)."""
        cfg = self.config
        if warmup:  # glimpse reconstruction: mean over batch x K of the per-glimpse squared error
            rec = ((out.glimpses - out.decoded[:, :, 1:]) ** 2).flatten(2).sum(2).mean()
        else:
            rec = ((images - out.reconstruction) ** 2).flatten(1).sum(1).mean()
        scale_mu = math.log(cfg.scale_prior / (1.0 - cfg.scale_prior + 1e-5))
        terms = {
            "kl_chamfer": chamfer_kl(out.anchors, out.proposals.detach(), cfg.kp_prior_std).mean(),
            "kl_offset": gaussian_kl_per_image(
                out.offset_mu, out.offset_logvar, 0.0, cfg.offset_prior_std
            ).mean(),
            "kl_scale": gaussian_kl_per_image(out.mu_s, out.logvar_s, scale_mu, cfg.scale_prior_std).mean(),
            "kl_depth": gaussian_kl_per_image(out.mu_d, out.logvar_d, 0.0, 1.0).mean(),
            "kl_transparency": beta_kl(out.alpha_a, out.alpha_b, *cfg.transparency_prior).sum(1).mean(),
            "kl_features": gaussian_kl_per_image(out.mu_v, out.logvar_v, 0.0, 1.0).mean(),
            "kl_bg": gaussian_kl_per_image(out.mu_bg, out.logvar_bg, 0.0, 1.0).mean(),
        }
        kl = sum(v for k, v in terms.items() if k not in ("kl_features", "kl_bg"))
        kl = kl + cfg.kl_balance * (terms["kl_features"] + terms["kl_bg"])
        total = cfg.beta_rec * rec + cfg.beta_kl * kl
        logs = {"loss": total.item(), "rec": rec.item(), "kl": kl.item()}
        logs.update({k: v.item() for k, v in terms.items()})
        logs["transparency_l1"] = out.z_t.detach().sum(1).mean().item()
        return total, logs

    @torch.no_grad()
    def encode(self, images, num_particles: int | None = None) -> torch.Tensor:
        """(N, K, 14) deterministic entity vectors (spec §4.2 order), whatever self.training is.

        The background branch is skipped: its output is not part of the vector (spec §4.1 drops it).
        """
        self.check_images(images)
        k = self.config.num_particles if num_particles is None else num_particles
        if not 1 <= k <= self.config.num_proposals:
            raise ValueError(f"DLP.encode: num_particles = {k}; expected 1..{self.config.num_proposals}")
        if images.shape[0] == 0:
            return images.new_zeros((0, k, self.config.entity_dim), dtype=torch.float32)
        parts = []
        with self._autocast(images.device):
            for chunk in images.float().split(self.config.chunk_size):
                out = self._posterior(
                    chunk, stochastic=False, warmup=False, noisy=False, generator=None, num_particles=k
                )
                parts.append(out.entities())
        return torch.cat(parts)

    @torch.no_grad()
    def background_latent(self, images, sample: bool = False, generator=None) -> torch.Tensor:
        """(N, bg_feature_dim) background latent: the mean, or (sample=True) a stochastic pass's sample as
        the reference's subgoal renderer uses (spec §6)."""
        out = self._run(
            images, deterministic=not sample, warmup=False, noisy=False, generator=generator, render=False
        )
        return out.z_bg.float()

    @torch.no_grad()
    def decode_particles(self, particles: torch.Tensor, bg_latent: torch.Tensor) -> torch.Tensor:
        """Render un-normalised entity vectors (N, K', 14) with a background latent (N, Fbg) -> (N, 3, H, W).

        Spec §6: z_p = o[0:2], z_s = o[2:4] (logits), z_d = o[4], z_t = o[5] (not clamped, as in the
        reference), z_v = o[6:]. Works for any K'. The image is clamped to [0, 1] for display.
        """
        cfg = self.config
        if particles.dim() != 3 or particles.shape[-1] != cfg.entity_dim:
            raise ValueError(
                f"DLP.decode_particles: particles must be (N, K, {cfg.entity_dim}); "
                f"got {tuple(particles.shape)}"
            )
        if bg_latent.shape != (particles.shape[0], cfg.bg_feature_dim):
            raise ValueError(
                f"DLP.decode_particles: bg_latent must be ({particles.shape[0]}, {cfg.bg_feature_dim}); "
                f"got {tuple(bg_latent.shape)}"
            )
        o = particles.float()
        out = DLPOutput(**{f.name: None for f in dataclasses.fields(DLPOutput)})
        out.z_p, out.z_s, out.z_d, out.z_t, out.z_v = (
            o[..., 0:2],
            o[..., 2:4],
            o[..., 4],
            o[..., 5],
            o[..., 6:],
        )
        out.z_bg = bg_latent.float()
        with self._autocast(particles.device):
            self._render(out, noisy=False, generator=None)
        return out.reconstruction.clamp(0.0, 1.0)

    @torch.no_grad()
    def reconstruct(self, images) -> torch.Tensor:
        """Deterministic full reconstruction (N, 3, H, W)."""
        return self.forward(images, deterministic=True).reconstruction
