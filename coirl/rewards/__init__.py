"""Rewards (paper section 3.3, :mod:`.terms`) and the closed-loop score as a reward (``kind: pdm``,
:mod:`.pdm`); their box geometry is :mod:`coirl.geometry`, shared with the metrics."""

from coirl.rewards.pdm import pdm_rewards, pdm_subscores
from coirl.rewards.terms import RewardConfig, boxes_overlap_fcl, collision_flags, compute_rewards

__all__ = [
    "RewardConfig",
    "boxes_overlap_fcl",
    "collision_flags",
    "compute_rewards",
    "pdm_rewards",
    "pdm_subscores",
]
