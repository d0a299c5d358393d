"""DDPM pieces shared by the Subgoal Diffuser and EC-Diffuser, and the Subgoal Diffuser itself.

- ``CosineSchedule``: the cosine beta schedule (offset 0.008) with T steps (10 in the paper), and the
  posterior coefficients of the reverse step.
- ``AdaLNTransformer``: full self-attention over a set of tokens, every block modulated (AdaLN) by a
  conditioning vector; the denoiser of both diffusion models.
- ``SubgoalDiffuser``: p(subgoal | state, goal) over entity sets. Tokens are the entities of three sets
  (state, noisy subgoal, goal) with a learned affiliation embedding per set; only the subgoal set is
  noised (the state and the goal are clean inputs); epsilon prediction; L1 loss on the subgoal set.
  Sampling draws N candidates per (state, goal) as one batched reverse chain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from hecrl_agents.eit import EntityAttention
from hecrl_agents.networks import Float32Linear


class CosineSchedule(nn.Module):
    """Nichol & Dhariwal's cosine schedule: abar(k) = cos^2(((k / T) + s) / (1 + s) * pi / 2) / abar(0),
    beta_t = min(1 - abar(t + 1) / abar(t), 0.999), t = 0..T-1."""

    def __init__(self, steps: int = 10, offset: float = 0.008):
        super().__init__()
        if steps < 1:
            raise ValueError(f"diffusion steps must be >= 1, got {steps}")
        self.steps = steps
        k = torch.arange(steps + 1, dtype=torch.float64)
        f = torch.cos(((k / steps) + offset) / (1 + offset) * math.pi / 2) ** 2
        abar_k = f / f[0]
        betas = torch.clamp(1 - abar_k[1:] / abar_k[:-1], 0.0, 0.999)
        alphas = 1 - betas
        abar = torch.cumprod(alphas, 0)
        abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
        posterior_var = betas * (1 - abar_prev) / (1 - abar)
        tables = {
            "betas": betas,
            "alphas_cumprod": abar,
            "alphas_cumprod_prev": abar_prev,
            "posterior_variance": posterior_var,
            "sqrt_abar": abar.sqrt(),
            "sqrt_one_minus_abar": (1 - abar).sqrt(),
            "sqrt_recip_abar": (1 / abar).sqrt(),
            "sqrt_recip_abar_minus_one": (1 / abar - 1).sqrt(),
            "posterior_mean_coef_x0": betas * abar_prev.sqrt() / (1 - abar),
            "posterior_mean_coef_xt": (1 - abar_prev) * alphas.sqrt() / (1 - abar),
            "posterior_std": torch.exp(0.5 * torch.log(torch.clamp(posterior_var, min=1e-20))),
        }
        for name, value in tables.items():
            self.register_buffer(name, value.float(), persistent=False)


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """[sin(t f_k), cos(t f_k)] with f_k = exp(-k ln(10000) / (dim/2 - 1)), k = 0..dim/2-1."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / (half - 1)
    )
    angles = t.float()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class AdaLNBlock(nn.Module):
    """x += gate1 * Attn(LN(x) (1 + scale1) + shift1); x += gate2 * MLP(LN(x) (1 + scale2) + shift2),
    LN without affine parameters, the six modulation vectors a linear map of the conditioning c."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.attn = EntityAttention(dim, heads)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))
        self.modulation = nn.Linear(dim, 6 * dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, N, d); cond (B, 1, d) (one vector for all tokens) or (B, N, d) (one per token)."""
        scale1, shift1, scale2, shift2, gate1, gate2 = self.modulation(cond).chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale1) + shift1
        x = x + gate1 * self.attn(h, h)
        return x + gate2 * self.mlp(self.norm2(x) * (1 + scale2) + shift2)


class AdaLNTransformer(nn.Module):
    """``layers`` AdaLN blocks, then LN(x) (1 + gamma(c)) + beta(c) and a bias-free linear head.

    ``zero_init``: start the modulation maps at zero (DiT's choice). The reference re-initialises every
    linear map here with N(0, 0.02) after constructing it, which undoes its zero init; that is the default.
    """

    def __init__(self, dim: int, heads: int, layers: int, zero_init: bool = False):
        super().__init__()
        self.blocks = nn.ModuleList(AdaLNBlock(dim, heads) for _ in range(layers))
        self.final_norm = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.final_modulation = nn.Linear(dim, 2 * dim)
        self.head = nn.Linear(dim, dim, bias=False)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        if zero_init:
            for m in [b.modulation for b in self.blocks] + [self.final_modulation]:
                nn.init.zeros_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x, cond)
        gamma, beta = self.final_modulation(cond).chunk(2, dim=-1)
        return self.head(self.final_norm(x) * (1 + gamma) + beta)


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))


def row_noise(generator, rows: int, shape: tuple[int, ...], device) -> torch.Tensor:
    """Standard normal noise (rows, *shape): from one generator (or torch's global one), or row by row from
    a sequence of one generator per row, so that each row's noise depends on its own generator alone."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn((rows, *shape), device=device, generator=generator)
    if len(generator) != rows:
        raise ValueError(f"{len(generator)} generators for {rows} rows; pass one per row (or a single one)")
    return torch.stack([torch.randn(shape, device=device, generator=gen) for gen in generator])


@dataclass
class DiffuserConfig:
    """The Subgoal Diffuser (defaults: the paper's)."""

    steps: int = 10
    """Denoising steps T of the DDPM."""
    embed_dim: int = 64
    """Token width d."""
    heads: int = 8
    """Attention heads."""
    layers: int = 8
    """AdaLN transformer blocks."""
    hidden_dim: int = 256
    """Width of the entity projection, decoder and time MLP."""
    zero_init: bool = False
    """Zero-initialise the AdaLN maps (the reference's N(0, 0.02) re-init is the default)."""


class SubgoalDenoiser(nn.Module):
    """epsilon-hat(x_t, t) of the subgoal slot, (B, M, F), for x_t (B, 3, M, F): slot 0 the state, 1 the
    noisy subgoal, 2 the goal (the clean state and goal slots have nothing to predict: not decoded)."""

    def __init__(self, feature_dim: int, config: DiffuserConfig, views: int = 1):
        super().__init__()
        d = config.embed_dim
        self.feature_dim = feature_dim
        self.views = views
        self.project = _mlp(feature_dim, config.hidden_dim, d)
        self.entity_embedding = nn.Parameter(0.02 * torch.randn(views, d))  # one per view
        self.time_mlp = _mlp(d, config.hidden_dim, d)
        self.transformer = AdaLNTransformer(d, config.heads, config.layers, config.zero_init)
        self.slot_embedding = nn.Parameter(0.02 * torch.randn(3, d))
        # epsilon-hat in float32 also under bfloat16 autocast: x0-hat multiplies its error by up to ~200
        self.decode = nn.Sequential(
            nn.Linear(d, config.hidden_dim), nn.GELU(), Float32Linear(config.hidden_dim, feature_dim)
        )

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``t``: (B,) steps, or (1,) when every row is at the same step (sampling: the time embedding and
        the AdaLN modulations are then computed once and broadcast)."""
        b, slots, m, f = x.shape
        d = self.slot_embedding.shape[1]
        if m % self.views:
            raise ValueError(f"{m} entity tokens do not split into {self.views} equal views")
        tau = self.time_mlp(sinusoidal_embedding(t, d))  # (B, d)
        tokens = self.project(x).view(b, slots, self.views, m // self.views, d)
        tokens = tokens + self.entity_embedding[None, None, :, None] + tau[:, None, None, None]
        tokens = tokens.view(b, slots, m, d) + self.slot_embedding[None, :, None]
        out = self.transformer(tokens.view(b, slots * m, d), tau[:, None])
        return self.decode(out.view(b, slots, m, d)[:, 1])  # only the subgoal slot's epsilon is used


class SubgoalDiffuser(nn.Module):
    """p(subgoal | s, g) over normalised entity sets (B, M, F): ``loss`` to train, ``sample`` to act."""

    def __init__(self, feature_dim: int, config: DiffuserConfig | None = None, views: int = 1):
        super().__init__()
        self.config = config or DiffuserConfig()
        self.feature_dim = feature_dim
        self.schedule = CosineSchedule(self.config.steps)
        self.denoiser = SubgoalDenoiser(feature_dim, self.config, views)

    def _check(self, s: torch.Tensor, g: torch.Tensor) -> None:
        if s.ndim != 3 or s.shape != g.shape or s.shape[-1] != self.feature_dim:
            raise ValueError(
                f"state {tuple(s.shape)} and goal {tuple(g.shape)} must both be (B, M, {self.feature_dim})"
            )

    def loss(self, s: torch.Tensor, subgoal: torch.Tensor, g: torch.Tensor, generator=None) -> torch.Tensor:
        """Mean |epsilon-hat - epsilon| over the subgoal slot (the state and goal slots are clean inputs,
        so there is nothing to predict there; the reference's loss adds a constant for them)."""
        self._check(s, g)
        return self.loss_given_noise(s, subgoal, g, *self.draw_noise(subgoal, generator))

    def draw_noise(self, subgoal: torch.Tensor, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The random inputs of one ``loss``: steps t (B,) and epsilon, drawn outside any compiled code."""
        t = torch.randint(0, self.schedule.steps, (len(subgoal),), device=subgoal.device, generator=generator)
        return t, torch.randn(subgoal.shape, device=subgoal.device, generator=generator)

    def loss_given_noise(self, s, subgoal, g, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """``loss`` with its random inputs given: a pure function (what torch.compile wraps)."""
        sch = self.schedule
        noisy = sch.sqrt_abar[t, None, None] * subgoal + sch.sqrt_one_minus_abar[t, None, None] * noise
        eps = self.denoiser(torch.stack([s, noisy, g], dim=1), t)
        return (eps.float() - noise).abs().mean()

    @torch.no_grad()
    def sample(
        self, s: torch.Tensor, g: torch.Tensor, num_samples: int, generator=None, denoise=None
    ) -> torch.Tensor:
        """``num_samples`` subgoal candidates per row of (s, g): (B, N, M, F), one batched reverse chain.

        ``generator``: one torch.Generator, or one per row (see ``row_noise``). ``denoise(x_t, t)``: the
        denoiser to call (default: ``self.denoiser``; the agent passes a compiled one)."""
        self._check(s, g)
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        denoise = self.denoiser if denoise is None else denoise
        sch = self.schedule
        b, m, f = s.shape
        s = s.repeat_interleave(num_samples, dim=0)
        g = g.repeat_interleave(num_samples, dim=0)
        x = row_noise(generator, b, (num_samples, m, f), s.device).view(b * num_samples, m, f)
        for step in reversed(range(sch.steps)):
            t = torch.full((1,), step, device=s.device, dtype=torch.long)  # one step for all rows
            eps = denoise(torch.stack([s, x, g], dim=1), t).float()
            x0 = sch.sqrt_recip_abar[step] * x - sch.sqrt_recip_abar_minus_one[step] * eps
            x = sch.posterior_mean_coef_x0[step] * x0 + sch.posterior_mean_coef_xt[step] * x
            if step > 0:
                noise = row_noise(generator, b, (num_samples, m, f), s.device).view(x.shape)
                x = x + sch.posterior_std[step] * noise
        return x.view(b, num_samples, m, f)
