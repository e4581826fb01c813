"""Group sampling from the per-step Gaussian policy (paper section 3.3 and Appendix A).

``pi_i = N(mu_i, sigma_i^2 I)`` over the 2D displacement of step i.
Step-aware sampling (Algorithm 1): group i keeps the mean at every step except step i, which is
drawn ``a_i = mu_i + sigma_i * eps``; so ``n x G`` trajectories per sample. Naive sampling (the
ablation) draws all steps at once.

Two policy-gradient estimators (``estimator``, the module's ``pg_estimator``):

- ``"score_function"`` (the paper's equation, default): the log-probabilities
  ``sum_t log pi_t(a_t)`` are taken at DETACHED actions, so gradients reach ``mu`` and
  ``sigma`` only through the density (score-function / REINFORCE estimator).
- ``"release"``: the authors' release, arithmetic reproduced (SEU-zxj/CoIRL-AD,
  ``projects/mmdet3d_plugin/CoIRL/CoIRL.py::forward_pts_train`` and
  ``dense_heads/waypoint_query_decoder.py::WaypointHead_RL.forward / compute_actor_loss``).
  The policy is ``torch.distributions.MultivariateNormal(mu, covariance_matrix=sigma^2 I_2)``
  per step; the samples come from ``policy.rsample`` (reparameterised, NOT detached); each
  group is the NON-detached mean ``policy.mean`` repeated, with step i replaced by the sample;
  and ``policy.log_prob`` is taken of that same tensor (Cholesky-based: Mahalanobis term by a
  triangular solve, ``half_log_det`` = sum of the log Cholesky diagonal). Then
  ``(a - mu) / sigma = eps`` does not depend on ``mu`` or ``sigma``, every step that is the mean
  has ``a - mu = 0`` exactly, and what is left of ``d log pi`` is the ``-2 log sigma_t`` of every
  step, equal for all G samples of a group. Multiplied by the z-scored advantages, which sum
  to zero over the group, the actor loss has zero gradient: exactly 0 on ``mu``, and on
  ``sigma`` float rounding of that zero sum (1e-12 in float64, 1e-5 in float32 in
  ``tests/test_rl.py``; larger for groups of nearly equal returns, whose z-scores are rounding
  noise divided by ``std + 1e-6``). So the release's RL actor learns only from ``beta L_bc``
  and the competition. The release also z-scores with the unbiased std (``Tensor.std``);
  the module passes ``unbiased=True`` to the advantages with this estimator. The actions used for rewards and imagination are detached in both estimators
  (the release detaches them there too).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.distributions import MultivariateNormal

_LOG_2PI = math.log(2.0 * math.pi)
ESTIMATORS: tuple[str, ...] = ("score_function", "release")


def gaussian_log_prob(actions: Tensor, mu: Tensor, sigma: Tensor) -> Tensor:
    """Isotropic 2D Gaussian log-density per step: ``actions, mu [*, n, 2], sigma [*, n] -> [*, n]``.

    ``log N(a; mu, sigma^2 I_2) = -||a - mu||^2 / (2 sigma^2) - 2 log sigma - log(2 pi)``.
    """
    sq = ((actions - mu) ** 2).sum(-1)
    return -0.5 * sq / sigma**2 - 2.0 * torch.log(sigma) - _LOG_2PI


def release_policy(mu: Tensor, sigma: Tensor) -> MultivariateNormal:
    """The release's per-step policy: ``MultivariateNormal(mu, I_2 * sigma^2)``; ``mu [*, n, 2], sigma [*, n]``.

    As ``WaypointHead_RL.forward`` (``simple_gaussian``): ``Sigma = eye(2) * (std ** 2)``.
    """
    eye = torch.eye(2, device=mu.device, dtype=mu.dtype)
    return MultivariateNormal(mu, covariance_matrix=eye * (sigma**2)[..., None, None])


def release_log_prob(actions: Tensor, mu: Tensor, sigma: Tensor) -> Tensor:
    """``release_policy(mu, sigma).log_prob(actions)``: ``actions, mu [*, n, 2], sigma [*, n] -> [*, n]``
    (leading dims broadcast). Equal to :func:`gaussian_log_prob` up to float rounding."""
    return release_policy(mu, sigma).log_prob(actions)


LOG_PROBS = {"score_function": gaussian_log_prob, "release": release_log_prob}


def _check(mu: Tensor, sigma: Tensor, group_size: int, estimator: str) -> None:
    if mu.dim() != 3 or mu.shape[-1] != 2:
        raise ValueError(f"sampling: mu must be [B, n, 2], got {tuple(mu.shape)}")
    if sigma.shape != mu.shape[:-1]:
        raise ValueError(f"sampling: sigma must be [B, n] = {tuple(mu.shape[:-1])}, got {tuple(sigma.shape)}")
    if group_size < 1:
        raise ValueError(f"sampling: group_size must be >= 1, got {group_size}")
    if estimator not in ESTIMATORS:
        raise ValueError(f"sampling: estimator {estimator!r} is not one of {', '.join(ESTIMATORS)}")


def _release_noise(mu: Tensor, sigma: Tensor, eps: Tensor) -> Tensor:
    """``rsample``'s arithmetic: ``scale_tril @ eps`` per step, ``eps [B, n, G, 2] -> [B, n, G, 2]``
    (differentiable in ``sigma`` through the Cholesky factor, as in the release)."""
    tril = release_policy(mu, sigma).scale_tril  # [B, n, 2, 2]
    return torch.matmul(tril[:, :, None], eps.unsqueeze(-1)).squeeze(-1)


def step_aware_sample(
    mu: Tensor, sigma: Tensor, group_size: int, generator: torch.Generator | None = None,
    estimator: str = "score_function",
) -> dict[str, Tensor]:
    """Step-aware group sampling.

    ``mu [B, n, 2], sigma [B, n] ->`` dict with
    ``actions [B, n, G, n, 2]`` (detached; group i equals ``mu`` exactly except at step i),
    ``logp_steps [B, n, G, n]`` (``log pi_t(a_t)`` per step t) and ``logp [B, n, G]`` (their sum
    over t; both differentiable in ``mu``, ``sigma``; see the
    module docstring for the two estimators), ``step [n]`` (the sampled step of each group).
    """
    _check(mu, sigma, group_size, estimator)
    b, n, _ = mu.shape
    eps = torch.randn(b, n, group_size, 2, generator=generator, device=mu.device, dtype=mu.dtype)
    if estimator == "release":
        sample = mu[:, :, None] + _release_noise(mu, sigma, eps)  # rsample: [B, n(t), G, 2]
        groups = mu[:, None, None].repeat(1, n, group_size, 1, 1)  # [B, n(i), G, n(t), 2], from the mean
        for i in range(n):
            groups[:, i, :, i] = sample[:, i]
        steps = release_log_prob(groups, mu[:, None, None], sigma[:, None, None])
        return {"actions": groups.detach(), "logp_steps": steps, "logp": steps.sum(-1),
                "step": torch.arange(n, device=mu.device)}
    mu_d, sigma_d = mu.detach(), sigma.detach()
    noise = sigma_d[:, :, None, None] * eps  # [B, n(i), G, 2]
    onehot = torch.eye(n, device=mu.device, dtype=mu.dtype)  # [n(i), n(t)]
    actions = mu_d[:, None, None] + onehot[None, :, None, :, None] * noise[:, :, :, None, :]
    steps = gaussian_log_prob(actions, mu[:, None, None], sigma[:, None, None])  # [B, n(i), G, n(t)]
    return {"actions": actions, "logp_steps": steps, "logp": steps.sum(-1), "step": torch.arange(n, device=mu.device)}


def naive_sample(
    mu: Tensor, sigma: Tensor, group_size: int, generator: torch.Generator | None = None,
    estimator: str = "score_function",
) -> dict[str, Tensor]:
    """Naive group sampling (all steps drawn): ``actions [B, 1, G, n, 2]`` (detached), ``logp_steps
    [B, 1, G, n]``, ``logp [B, 1, G]``."""
    _check(mu, sigma, group_size, estimator)
    b, n, _ = mu.shape
    eps = torch.randn(b, 1, group_size, n, 2, generator=generator, device=mu.device, dtype=mu.dtype)
    if estimator == "release":
        noise = _release_noise(mu, sigma, eps[:, 0].transpose(1, 2))  # [B, n, G, 2]
        actions = (mu[:, :, None] + noise).transpose(1, 2)[:, None]  # [B, 1, G, n, 2], not detached
        steps = release_log_prob(actions, mu[:, None, None], sigma[:, None, None])
        return {"actions": actions.detach(), "logp_steps": steps, "logp": steps.sum(-1)}
    actions = mu.detach()[:, None, None] + sigma.detach()[:, None, None, :, None] * eps
    steps = gaussian_log_prob(actions, mu[:, None, None], sigma[:, None, None])
    return {"actions": actions, "logp_steps": steps, "logp": steps.sum(-1)}
