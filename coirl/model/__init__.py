"""The networks of CoIRL-AD as plain ``nn.Module``s (no Lightning)."""

from coirl.model.actor import MASKS, Actor, waypoint_mask
from coirl.model.critic import Critic
from coirl.model.perception import BACKBONES, ImageEncoder, LatentExtractor, PositionEncoder
from coirl.model.world_model import LatentWorldModel

__all__ = [
    "BACKBONES",
    "MASKS",
    "Actor",
    "Critic",
    "ImageEncoder",
    "LatentExtractor",
    "LatentWorldModel",
    "PositionEncoder",
    "waypoint_mask",
]
