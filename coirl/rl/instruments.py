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
- ``wm_chain_*`` (``imagination_horizon`` > 1): the world model's error along the IL actor's
  imagined chain (:func:`world_model_drift`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from coirl.rl import imagination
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


@torch.no_grad()
def world_model_drift(world_model: torch.nn.Module, actor: torch.nn.Module, prev: dict, cur: dict, cmd: Tensor,
                      horizon: int, ego: Tensor | None = None) -> dict[str, Tensor]:
    """How the world model's error grows when it is applied to its own output (issue 31), on the
    IL actor's chains: eval mode (no dropout, no random draw), no gradient.

    Chain A starts at the logged ``s_{T-3}`` (``prev["tokens"] [B, N_t, D]``) with the logged plan
    ``mu_{T-3}``, chain B at the logged ``s_T`` (``cur["tokens"]``); both then re-plan with the
    actor's mean plan (command ``cmd [B, n_modes]`` and ego input ``ego [B, k]`` or None of frame
    T, held along the chain) at each imagined state, for
    ``horizon`` H steps. A_k and B_{k-1} both stand for the state k - 1 world-model steps after
    T. The batch holds no logged frame after T, so only step 1 meets a real frame:

    - ``wm_chain_error_step1``: MSE(A_1, s_T), the one-step error on the real transition;
    - ``wm_chain_gap_step{k}``, k = 2 .. H: MSE(A_k, B_{k-1}), what the first step's error has
      become after k - 1 further world-model steps (the gap between imagining from an imagined
      and from the real state; it says nothing of B's own error);
    - ``wm_chain_copy_error``: MSE(s_{T-3}, s_T), a copy predictor's error, for scale.
    """
    was = world_model.training, actor.training
    world_model.eval()
    actor.eval()
    try:
        def plan(first: Tensor | None):
            return lambda k, s: first if (k == 0 and first is not None) else actor.plan(s, cmd, ego)["mu"]

        s_prev, s_cur = prev["tokens"].detach(), cur["tokens"].detach()
        a = imagination.imagine(world_model, s_prev, plan(prev["mu"].detach()), horizon)[0]  # [B, H+1, N_t, D]
        b = imagination.imagine(world_model, s_cur, plan(None), horizon - 1)[0] if horizon > 1 else None
    finally:
        world_model.train(was[0])
        actor.train(was[1])
    out = {"wm_chain_error_step1": ((a[:, 1] - s_cur) ** 2).mean(),
           "wm_chain_copy_error": ((s_prev - s_cur) ** 2).mean()}
    for k in range(2, horizon + 1):
        out[f"wm_chain_gap_step{k}"] = ((a[:, k] - b[:, k - 1]) ** 2).mean()
    return out
