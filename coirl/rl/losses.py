"""Losses of the IL and RL actors, the world model and the critic (paper sections 3.1, 3.3, Appendix).

Every ``weight`` is an optional per-sample weight ``[B]`` (e.g. ``fut_valid_flag`` or
``has_prev``); a weighted loss is ``sum_b w_b * loss_b / sum_b w_b`` (0 when all weights are 0).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from coirl.rl.sampling import gaussian_log_prob


def _weighted_mean(per_elem: Tensor, weight: Tensor | None) -> Tensor:
    """Mean of ``per_elem [B, ...]``, optionally weighted per sample by ``weight [B]``."""
    if weight is None:
        return per_elem.mean()
    if weight.shape != per_elem.shape[:1]:
        raise ValueError(f"losses: weight must be [B={per_elem.shape[0]}], got {tuple(weight.shape)}")
    w = weight.to(per_elem.dtype).reshape(-1, *([1] * (per_elem.dim() - 1))).expand_as(per_elem)
    return (w * per_elem).sum() / w.sum().clamp_min(1e-12)


def actor_loss(logp: Tensor, advantage: Tensor, weight: Tensor | None = None) -> Tensor:
    """Group policy-gradient loss ``-mean(A.detach() * logp)`` over ``[B, K, G]`` (Algorithm 1, /n and /G)."""
    if logp.shape != advantage.shape:
        raise ValueError(f"actor_loss: logp {tuple(logp.shape)} and advantage {tuple(advantage.shape)} differ")
    return -_weighted_mean(advantage.detach() * logp, weight)


def critic_loss(v_s: Tensor, target: Tensor, weight: Tensor | None = None) -> Tensor:
    """Dreaming-critic loss ``mean_{K,G} (V(s) - target.detach())^2``; ``v_s [B]``, ``target [B, K, G]``."""
    if v_s.shape != target.shape[:1]:
        raise ValueError(f"critic_loss: v_s must be [B={target.shape[0]}], got {tuple(v_s.shape)}")
    err = (v_s.reshape(-1, *([1] * (target.dim() - 1))) - target.detach()) ** 2
    return _weighted_mean(err, weight)


def bc_nll(mu: Tensor, sigma: Tensor, expert: Tensor, mask: Tensor,
           log_prob: Callable[[Tensor, Tensor, Tensor], Tensor] = gaussian_log_prob) -> Tensor:
    """BC regulariser ``L_bc = -sum_i log pi_i(a_i^e)``, masked, summed over steps, mean over batch.

    ``mu, expert [B, n, 2]``, ``sigma, mask [B, n]`` -> scalar. ``log_prob`` is the per-step
    density (``sampling.LOG_PROBS``: the release's ``MultivariateNormal`` one with
    ``pg_estimator="release"``, as its ``loss_rl_bc``).
    """
    nll = -log_prob(expert, mu, sigma)  # [B, n]
    return (nll * mask.to(nll.dtype)).sum(-1).mean()


IMITATION_NORMS: tuple[str, ...] = ("valid", "all")


def imitation_l1(pred: Tensor, expert: Tensor, mask: Tensor, norm: str = "valid") -> Tensor:
    """The imitation loss ``L_imi``: the masked L1 of the per-step displacements.

    ``pred, expert [B, n, 2]``, ``mask [B, n]`` -> scalar. ``norm``: ``"valid"`` divides the masked
    sum by the number of valid (step, coordinate) entries of the batch (0 when none is valid), so a
    sample with k < n valid steps weighs each of its entries n / k times more; ``"all"`` divides by
    all ``B x n x 2`` entries, masked ones included (the releases: mmdet's ``L1Loss`` with the mask
    as weight and no ``avg_factor``, i.e. the masked sum over the 12 entries of a sample).
    """
    m = mask.to(pred.dtype)[..., None].expand_as(pred)
    total = ((pred - expert).abs() * m).sum()
    return total / (m.numel() if norm == "all" else m.sum().clamp_min(1.0))


def world_model_mse(pred: Tensor, target: Tensor, weight: Tensor | None = None) -> Tensor:
    """``L_wm = MSE(s'_hat, s'.detach())``; ``pred, target [B, N, D]``, ``weight [B]`` optional."""
    if pred.shape != target.shape:
        raise ValueError(f"world_model_mse: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    return _weighted_mean((pred - target.detach()) ** 2, weight)


def ppo_lite_loss(
    logp_new: Tensor, logp_old: Tensor, advantage: Tensor, clip: float = 0.2, weight: Tensor | None = None
) -> Tensor:
    """Clipped-ratio surrogate (PPO) on ``[B, K, G]``: ``-mean(min(r A, clip(r, 1-c, 1+c) A))``, ``r = exp(logp_new - logp_old)``.

    On-policy inside the world model (Appendix "other RL methods"): ``logp_old`` and ``advantage`` are detached.
    """
    ratio = torch.exp(logp_new - logp_old.detach())
    adv = advantage.detach()
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    return -_weighted_mean(surrogate, weight)


def cql_penalty(q_data: Tensor, q_sampled: Tensor, alpha: float = 1.0) -> Tensor:
    """Conservative Q penalty ``alpha * mean_b(logsumexp_m q_sampled[b, m] - q_data[b])``; ``q_data [B]``, ``q_sampled [B, M]``."""
    if q_sampled.dim() != 2 or q_data.shape != q_sampled.shape[:1]:
        raise ValueError(f"cql_penalty: need q_data [B], q_sampled [B, M]; got {tuple(q_data.shape)}, {tuple(q_sampled.shape)}")
    return alpha * (torch.logsumexp(q_sampled, dim=-1) - q_data).mean()
