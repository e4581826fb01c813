"""Rewards (paper section 3.3); their box geometry is :mod:`coirl.geometry`, shared with the metrics."""

from coirl.rewards.terms import RewardConfig, boxes_overlap_fcl, collision_flags, compute_rewards

__all__ = [
    "RewardConfig",
    "boxes_overlap_fcl",
    "collision_flags",
    "compute_rewards",
]
