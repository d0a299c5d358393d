"""DLPv2 loss terms (spec encoders.md §3): Gaussian and Beta KLs, the keypoint Chamfer-KL, Beta sampling.

Every function returns per-image values (summed over particles and attribute dimensions) so the caller
averages over the batch once; nothing here reduces over the batch.
"""

from __future__ import annotations

import math

import torch

BETA_EPS = 1e-5
"""Added inside every lgamma / digamma argument of the Beta KL (the reference's guard)."""


def gaussian_kl(mu: torch.Tensor, logvar: torch.Tensor, prior_mu: float, prior_logvar: float) -> torch.Tensor:
    """KL(N(mu, e^logvar) || N(prior_mu, e^prior_logvar)) per element (no reduction)."""
    prior_var = math.exp(prior_logvar)
    return -0.5 * (1.0 + logvar - prior_logvar - logvar.exp() / prior_var - (mu - prior_mu) ** 2 / prior_var)


def gaussian_kl_per_image(
    mu: torch.Tensor, logvar: torch.Tensor, prior_mu: float, prior_std: float
) -> torch.Tensor:
    """Gaussian KL summed over every dimension but the first (batch): the spec's 'summed over attribute
    dims and over particles'."""
    kl = gaussian_kl(mu.float(), logvar.float(), prior_mu, 2.0 * math.log(prior_std))
    return kl.flatten(1).sum(1)


def _log_beta_fn(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """ln B(x, y) with the reference's eps inside every lgamma."""
    e = BETA_EPS
    return torch.lgamma(x + e) + torch.lgamma(y + e) - torch.lgamma(x + y + e)


def beta_kl(a: torch.Tensor, b: torch.Tensor, prior_a: float, prior_b: float) -> torch.Tensor:
    """KL(Beta(a, b) || Beta(prior_a, prior_b)) per element (spec §3.2)."""
    e = BETA_EPS
    a0 = torch.full_like(a, prior_a)
    b0 = torch.full_like(b, prior_b)
    return (
        _log_beta_fn(a0, b0)
        - _log_beta_fn(a, b)
        + (a - a0) * torch.digamma(a + e)
        + (b - b0) * torch.digamma(b + e)
        + (a0 - a + b0 - b) * torch.digamma(a + b + e)
    )


def chamfer_kl(
    posterior: torch.Tensor, prior: torch.Tensor, prior_std: float = 1.0, posterior_logvar: float = 0.0
) -> torch.Tensor:
    """Keypoint Chamfer-KL per image (spec §3.3): sum_j min_i D_ij + sum_i min_j D_ij.

    D_ij = KL(N(posterior_i, e^posterior_logvar) || N(prior_j, prior_std^2)) summed over the 2 axes; with
    the reference's constants (std 1, log-variance 0) this is half the squared distance. posterior (N, A, 2),
    prior (N, B, 2); the prior side should be detached by the caller.
    """
    prior_var = prior_std**2
    diff = posterior.float().unsqueeze(2) - prior.float().unsqueeze(1)  # (N, A, B, 2); not cdist: its
    sq = (diff**2).sum(-1)  # gradient at zero distance is not defined
    const = -0.5 * 2 * (1.0 + posterior_logvar - math.log(prior_var) - math.exp(posterior_logvar) / prior_var)
    d = const + 0.5 * sq / prior_var
    return d.min(dim=1).values.sum(1) + d.min(dim=2).values.sum(1)


def beta_rsample(a: torch.Tensor, b: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Reparameterised Beta(a, b) sample as Ga / (Ga + Gb).

    The gamma draws are taken in float64: with concentrations near the prior's 0.1 a float32 gamma sample
    underflows to 0 about once in 10^4 draws, and 0 / 0 would poison the loss.
    """
    ga = torch._standard_gamma(a.double(), generator=generator)
    gb = torch._standard_gamma(b.double(), generator=generator)
    return (ga / (ga + gb)).to(a.dtype)


def beta_mean(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Deterministic transparency: the Beta mean a / (a + b)."""
    return a / (a + b)
