"""The actors' per-sample competition score (paper section 3.4), beside the competition.

It combines the training reward (:mod:`coirl.rewards`) and the planning metric's collision
check (:mod:`coirl.metrics`); living here, above both, it keeps them independent of each
other (neither imports the other).
"""

from __future__ import annotations

import torch
from torch import Tensor

from coirl.geometry import position_errors
from coirl.metrics import planning_errors
from coirl.rewards import RewardConfig, compute_rewards

COMPETITION_SCORES: tuple[str, ...] = ("release", "reward", "l2")


def competition_score(
    traj: Tensor, batch: dict, cfg: RewardConfig | None = None, kind: str = "release", collision_protocol: str = "raster"
) -> Tensor:
    """Per-sample score of an actor's mean trajectory for the competition (paper section 3.4).

    Args:
        traj: ``[B, n, 2]`` per-step displacements (the actor's mean plan).
        batch: the schema batch.
        cfg: the reward configuration (``kind="reward"`` only).
        kind:

            - ``"release"`` (the release's ``CompetitiveLearningMachine.give_score``,
              the scale the thresholds 1 / 10 were calibrated on):
              ``[no collision at any step] x (1/n) sum_t mask_t exp(-||d_t - d_t^e||)``
              on per-step displacements ``d``; the sum runs over the n steps and
              masked steps add 0 (the release's ``mean`` over all n).  The
              collision is the planning metric's (:func:`coirl.metrics.planning_errors`,
              ``collision_protocol`` "raster": the ST-P3 raster, as the release):
              its agents (vehicles and humans of the metric), steps where the
              expert collides exempt, and only for samples with
              ``fut_valid_flag`` (the release checks no collision otherwise).
            - ``"reward"``: mean over valid steps of the training reward of ``cfg``.
            - ``"l2"`` (ours, not the paper's): minus the mean over valid steps of
              the position error ||p_t - p_t^e|| in metres, the planning metric's
              L2.  exp(-||p_t - p_t^e||) saturates for errors of metres, so the
              reward score favours a plan precise on some samples and far off on
              others; ``"l2"`` ranks the actors as the evaluation's L2 does.

        collision_protocol: ``"raster"`` or ``"exact"`` (``kind="release"`` only;
            see :mod:`coirl.metrics.planning`).

    Returns:
        ``[B]`` scores (0 for samples without any valid step).
    """
    if traj.dim() != 3 or traj.shape[-1] != 2:
        raise ValueError(f"competition_score: traj must be [B, n, 2] displacements, got {tuple(traj.shape)}")
    if kind not in COMPETITION_SCORES:
        raise ValueError(f"competition_score: kind must be one of {COMPETITION_SCORES}, got {kind!r}")
    mask = batch["ego_fut_masks"].to(traj)
    if kind == "release":
        return _release_score(traj, batch, mask, collision_protocol)
    denom = mask.sum(dim=-1).clamp(min=1.0)
    if kind == "reward":
        reward = compute_rewards(traj[:, None], batch, cfg or RewardConfig())["reward"][:, 0]
        return reward.sum(dim=-1) / denom
    err = position_errors(traj, batch["ego_fut_trajs"].to(traj))
    return -(err * mask).sum(dim=-1) / denom


def _release_score(traj: Tensor, batch: dict, mask: Tensor, collision_protocol: str) -> Tensor:
    """The release's competition score ``[B]`` (see :func:`competition_score`)."""
    traj = traj.float()
    imitation = torch.exp(-(traj - batch["ego_fut_trajs"].to(traj)).norm(dim=-1)) * mask.float()  # [B, n]
    col = planning_errors(traj, batch, collision_protocol)["col"]  # [B, n]: the plan collides, the expert does not
    collided = (col > 0).any(dim=-1) & batch["fut_valid_flag"].bool().to(traj.device)
    return imitation.mean(dim=-1) * (~collided).to(traj.dtype)
