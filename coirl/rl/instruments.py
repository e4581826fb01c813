"""What the RL side learns from, measured (issue 24): read-only diagnostics of one RL iteration.

Every function reads detached tensors and draws no random number from the global RNGs, so the
training path is the same with or without them. They return scalars keyed for
``train/rl/<key>`` (TensorBoard) and the diagnostics history of a run (results.json).

Per sampled step i (step-aware groups: group i samples step i; naive sampling: one group, key
``all``):

- ``vref_std_step{i}`` / ``return_std_step{i}``: the within-group std of gamma V_ref(s'_hat) and
  of the returns R. The group z-score keeps only what varies within a group: V(s) is constant
  there (it cancels exactly), so gamma V_ref(s'_hat) reaches the actor only as far as its
  within-group spread is comparable to the returns'.
- ``collision_signal_step{i}``: the share of groups whose samples differ in collision outcome
  (some collide, some do not): how often the collision term can carry any signal at all.
- ``adv_corr_pggs``: the correlation over a group of the ADCGS advantage with the plain
  z-scored return (PGGS) on the same samples; 1 means the dreaming critic changes nothing.
- ``sigma_floor_share``: the share of (sample, step) sigmas at the lower bound ``sigma_min``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from coirl.rl.advantages import group_zscore


def _per_step(values: Tensor, name: str) -> dict[str, Tensor]:
    """``values [K]`` -> ``{name_step1: ..}`` (K > 1) or ``{name_all: ..}`` (K = 1)."""
    if values.numel() == 1:
        return {f"{name}_all": values.reshape(())}
    return {f"{name}_step{i + 1}": v for i, v in enumerate(values)}


def critic_signal(returns: Tensor, v_ref_next: Tensor, gamma: float, advantage: Tensor) -> dict[str, Tensor]:
    """``returns, v_ref_next, advantage [B, K, G]`` -> within-group stds per step and the
    ADCGS-PGGS advantage correlation (module docstring)."""
    out = _per_step((gamma * v_ref_next).std(-1, unbiased=False).mean(0), "vref_std")
    out.update(_per_step(returns.std(-1, unbiased=False).mean(0), "return_std"))
    # Pearson's correlation per group: the mean product of the two z-scores, without the z-score's
    # eps (it pulled groups whose spread is near 1e-6 towards 0: -0.54 against numpy's -0.80)
    a, b = group_zscore(advantage, eps=0.0), group_zscore(returns, eps=0.0)
    spread = (returns.std(-1) > 1e-6) & (advantage.std(-1) > 1e-6)  # groups where both vary
    corr = torch.where(spread, (a * b).mean(-1), torch.zeros_like(returns[..., 0]))
    out["adv_corr_pggs"] = corr[spread].mean() if spread.any() else torch.tensor(float("nan"), device=returns.device)
    return out


def collision_signal(collision: Tensor) -> dict[str, Tensor]:
    """``collision [B, K, G, n]`` (the reward's collision term, 1 = no collision) -> per step the
    share of groups where some samples collide and some do not."""
    collided = (collision < 1.0).any(-1)  # [B, K, G]
    mixed = collided.any(-1) & ~collided.all(-1)  # [B, K]
    return _per_step(mixed.float().mean(0), "collision_signal")


def sigma_floor(sigma: Tensor, sigma_min: float) -> dict[str, Tensor]:
    """``sigma [B, n]`` -> the share at the lower bound ``sigma_min`` (within float rounding)."""
    return {"sigma_floor_share": (sigma <= sigma_min * (1.0 + 1e-5)).float().mean()}


@torch.no_grad()
def world_model_error(world_model: torch.nn.Module, prev: dict, cur: dict) -> Tensor:
    """One-step error of the world model on an actor's logged transition: ``MSE(WM(s_{T-3},
    mu_{T-3}), s_T)`` with that actor's tokens ``[B, N_t, D]`` and mean plan; eval mode (no
    dropout, no random draw), no gradient."""
    was = world_model.training
    world_model.eval()
    try:
        pred = world_model(prev["tokens"].detach(), prev["mu"].detach())
    finally:
        world_model.train(was)
    return ((pred - cur["tokens"].detach()) ** 2).mean()
