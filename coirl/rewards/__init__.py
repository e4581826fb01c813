"""Rewards (paper section 3.3) and the box geometry they share with the metrics."""

from coirl.rewards.geometry import (
    box_corners,
    box_sample_points,
    boxes_overlap,
    ego_boxes_from_plan,
    plan_headings,
    points_in_bev,
)
from coirl.rewards.terms import (RewardConfig, agent_mask, boxes_overlap_fcl, collision_flags, competition_score,
                                 compute_rewards)

__all__ = [
    "RewardConfig",
    "agent_mask",
    "box_corners",
    "box_sample_points",
    "boxes_overlap",
    "boxes_overlap_fcl",
    "collision_flags",
    "competition_score",
    "compute_rewards",
    "ego_boxes_from_plan",
    "plan_headings",
    "points_in_bev",
]
