"""Group sampling from the per-step Gaussian policy (paper section 3.3 and Appendix A).

``pi_i = N(mu_i, sigma_i^2 I)`` over the 2D displacement of step i.
Step-aware sampling (Algorithm 1): group i keeps the mean at every step except step i, which is
drawn ``a_i = mu_i + sigma_i * eps``; so ``n x G`` trajectories per sample. Naive sampling (the
ablation) draws all steps at once. The log-probabilities ``sum_t log pi_t(a_t)`` are taken at
DETACHED actions, so gradients reach ``mu`` and ``sigma`` only through the density
(score-function / policy-gradient estimator).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(actions: Tensor, mu: Tensor, sigma: Tensor) -> Tensor:
    """Isotropic 2D Gaussian log-density per step: ``actions, mu [*, n, 2], sigma [*, n] -> [*, n]``.

    ``log N(a; mu, sigma^2 I_2) = -||a - mu||^2 / (2 sigma^2) - 2 log sigma - log(2 pi)``.
    """
    sq = ((actions - mu) ** 2).sum(-1)
    return -0.5 * sq / sigma**2 - 2.0 * torch.log(sigma) - _LOG_2PI


def _check(mu: Tensor, sigma: Tensor, group_size: int) -> None:
    if mu.dim() != 3 or mu.shape[-1] != 2:
        raise ValueError(f"sampling: mu must be [B, n, 2], got {tuple(mu.shape)}")
    if sigma.shape != mu.shape[:-1]:
        raise ValueError(f"sampling: sigma must be [B, n] = {tuple(mu.shape[:-1])}, got {tuple(sigma.shape)}")
    if group_size < 1:
        raise ValueError(f"sampling: group_size must be >= 1, got {group_size}")


def step_aware_sample(
    mu: Tensor, sigma: Tensor, group_size: int, generator: torch.Generator | None = None
) -> dict[str, Tensor]:
    """Step-aware group sampling.

    ``mu [B, n, 2], sigma [B, n] ->`` dict with
    ``actions [B, n, G, n, 2]`` (detached; group i equals ``mu`` exactly except at step i),
    ``logp [B, n, G]`` (``sum_t log pi_t(a_t)``, differentiable in ``mu``, ``sigma``),
    ``step [n]`` (the sampled step of each group).
    """
    _check(mu, sigma, group_size)
    b, n, _ = mu.shape
    eps = torch.randn(b, n, group_size, 2, generator=generator, device=mu.device, dtype=mu.dtype)
    mu_d, sigma_d = mu.detach(), sigma.detach()
    noise = sigma_d[:, :, None, None] * eps  # [B, n(i), G, 2]
    onehot = torch.eye(n, device=mu.device, dtype=mu.dtype)  # [n(i), n(t)]
    actions = mu_d[:, None, None] + onehot[None, :, None, :, None] * noise[:, :, :, None, :]
    logp = gaussian_log_prob(actions, mu[:, None, None], sigma[:, None, None]).sum(-1)  # [B, n, G]
    return {"actions": actions, "logp": logp, "step": torch.arange(n, device=mu.device)}


def naive_sample(
    mu: Tensor, sigma: Tensor, group_size: int, generator: torch.Generator | None = None
) -> dict[str, Tensor]:
    """Naive group sampling (all steps drawn): ``actions [B, 1, G, n, 2]``, ``logp [B, 1, G]``."""
    _check(mu, sigma, group_size)
    b, n, _ = mu.shape
    eps = torch.randn(b, 1, group_size, n, 2, generator=generator, device=mu.device, dtype=mu.dtype)
    actions = mu.detach()[:, None, None] + sigma.detach()[:, None, None, :, None] * eps
    logp = gaussian_log_prob(actions, mu[:, None, None], sigma[:, None, None]).sum(-1)
    return {"actions": actions, "logp": logp}
