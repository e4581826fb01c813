"""Group advantages (paper section 3.3).

ADCGS: ``A_long = (sum r + gamma * V_ref(s'_hat)) - V(s)`` (eq. long-term advantage), then
z-scored within each group of G samples (one group per sampled step for step-aware sampling).
Naive PGGS ("w/o wm"): the z-scored immediate return.
The std of the z-score is the biased one by default; the release (``torch.Tensor.std``,
``compute_actor_loss``) uses the unbiased one, chosen with ``unbiased=True``
(``pg_estimator="release"``).
"""

from __future__ import annotations

from torch import Tensor


def group_zscore(x: Tensor, eps: float = 1e-6, unbiased: bool = False) -> Tensor:
    """Z-score over the last dim: ``(x - mean) / (std + eps)``; ``[..., G] -> [..., G]``.

    The std is the biased one unless ``unbiased`` (the release's; needs G >= 2).
    A constant group gives zeros.
    """
    if unbiased and x.shape[-1] < 2:
        raise ValueError(f"group_zscore: the unbiased std needs groups of >= 2 samples, got {x.shape[-1]}")
    mean = x.mean(-1, keepdim=True)
    std = x.std(-1, unbiased=unbiased, keepdim=True)
    return (x - mean) / (std + eps)


def adcgs(returns: Tensor, v_s: Tensor, v_ref_next: Tensor, gamma: float = 0.5,
          unbiased: bool = False) -> dict[str, Tensor]:
    """Actor + dreaming critic with group sampling.

    ``returns [B, K, G]`` (sum of rewards of each sample), ``v_s [B]`` (learning critic on s),
    ``v_ref_next [B, K, G]`` (reference critic on the imagined s'_hat) ->
    dict(``target = R + gamma V_ref(s'_hat)``, ``a_long = target - V(s)``,
    ``advantage = group_zscore(a_long)``), all ``[B, K, G]``.
    """
    if returns.dim() != 3 or v_ref_next.shape != returns.shape:
        raise ValueError(
            f"adcgs: returns and v_ref_next must both be [B, K, G], got {tuple(returns.shape)}, {tuple(v_ref_next.shape)}"
        )
    if v_s.shape != returns.shape[:1]:
        raise ValueError(f"adcgs: v_s must be [B={returns.shape[0]}], got {tuple(v_s.shape)}")
    target = returns + gamma * v_ref_next
    a_long = target - v_s[:, None, None]
    return {"advantage": group_zscore(a_long, unbiased=unbiased), "target": target, "a_long": a_long}


def pggs(returns: Tensor, unbiased: bool = False) -> dict[str, Tensor]:
    """Naive policy gradient with group sampling: ``advantage = group_zscore(returns)``, ``[B, K, G]``."""
    return {"advantage": group_zscore(returns, unbiased=unbiased)}
