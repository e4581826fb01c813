"""Privileged perception (``model.perception: privileged``): what perfect perception gives.

The field's ceiling of perception (PlanT, CaRL): no cameras. The planner reads the logged
agents, the drivable area and the ego's history of a frame, all in that frame's lidar frame
(x right, y forward, metres; :mod:`coirl.datamodules.schema`), and emits the latent tokens
``s [B, N_t, D]`` the camera path gives, so the actors' planning, the world model, the critic
and the competition are unchanged.

Shared, once per frame (:class:`PrivilegedEncoder`, in the place of the image encoder):

- each agent: an MLP on :func:`agent_features` (box, velocity, class) -> one entry;
- the drivable area ``drivable_bev [200, 200]`` (0.5 m cells) averaged over 4 x 4 cells (2 m),
  then three stride-2 convolutions -> 7 x 7 entries, each with a learned position;
- the ego: an MLP on its two past velocities (``ego_his_trajs / 0.5 s``) -> one entry.

Every entry gets a learned embedding of its type (agent, map, ego). The result is the memory
``feats [B, A + 49 + 1, D]`` and its padding ``mask [B, A + 50]`` (the agents are padded per
batch; map and ego entries always exist, so no query reads an empty set).

Per actor (:class:`PrivilegedTokenizer`, in the place of the view queries, so the competition
exchanges it): ``N_t`` learned queries read the memory through one DETR decoder layer
(attention pooling, padding masked).

Velocity: the cache has none. It is the box's displacement to the next keyframe over 0.5 s
(``agent_fut_boxes[:, :, 0] - agent_boxes``), and 0 with a flag 0 where the agent is absent
then. So it knows each agent's next 0.5 s: an upper bound on what a tracker gives.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from coirl.datamodules.schema import BEV_RANGE, BEV_SIZE
from coirl.model.actor import mlp
from coirl.model.perception import decode_queries, query_decoder

# The batch keys of one frame (frame T-3: the same with the suffix ``_prev``).
FRAME_KEYS: tuple[str, ...] = ("agent_boxes", "agent_fut_boxes", "agent_fut_masks", "agent_cls", "agent_valid",
                               "drivable_bev", "ego_his_trajs")
NUM_CLASSES = 3  # AGENT_VEHICLE, AGENT_HUMAN, AGENT_OTHER
AGENT_FEATURES = 2 + 2 + 2 + 2 + 1 + NUM_CLASSES  # xy, cos / sin yaw, length / width, velocity, its flag, class
SIZE_SCALE, SPEED_SCALE = 5.0, 10.0  # metres, m/s: features of order 1
MAP_POOL = 4  # BEV cells averaged per map pixel: 200 -> 50 (2 m)
MAP_CHANNELS = (16, 32)
KEYFRAME_DT = 0.5


def agent_features(boxes: Tensor, fut_boxes: Tensor, fut_masks: Tensor, cls: Tensor, dt: float = KEYFRAME_DT) -> Tensor:
    """Per-agent inputs ``[B, A, AGENT_FEATURES]``.

    boxes ``[B, A, 5]`` (x, y, length, width, yaw), fut_boxes ``[B, A, n, 5]``, fut_masks
    ``[B, A, n]``, cls ``[B, A]`` -> (x, y) / 50 m, cos yaw, sin yaw, (length, width) / 5 m,
    velocity ``(fut_boxes[:, :, 0, :2] - xy) / dt`` / 10 m/s (0 where the next step is absent),
    that step's presence, the class one-hot.
    """
    xy, yaw = boxes[..., :2], boxes[..., 4:5]
    known = fut_masks[..., :1].to(boxes.dtype)
    vel = (fut_boxes[..., 0, :2] - xy) / dt * known
    onehot = F.one_hot(cls.clamp(0, NUM_CLASSES - 1), NUM_CLASSES).to(boxes.dtype)
    return torch.cat([xy / BEV_RANGE, yaw.cos(), yaw.sin(), boxes[..., 2:4] / SIZE_SCALE, vel / SPEED_SCALE, known,
                      onehot], dim=-1)


def map_input(drivable_bev: Tensor) -> Tensor:
    """``drivable_bev [B, 200, 200]`` bool -> ``[B, 1, 50, 50]`` in [-1, 1] (the drivable share of
    each 2 m cell, centred)."""
    if drivable_bev.dim() != 3 or drivable_bev.shape[1:] != (BEV_SIZE, BEV_SIZE):
        raise ValueError(f"privileged perception: drivable_bev must be [B, {BEV_SIZE}, {BEV_SIZE}], "
                         f"got {tuple(drivable_bev.shape)}")
    return F.avg_pool2d(drivable_bev[:, None].float(), MAP_POOL) * 2.0 - 1.0


class PrivilegedEncoder(nn.Module):
    """The shared part, once per frame: ``forward(frame) -> dict(feats [B, A + 50, D], mask [B, A + 50])``.

    ``frame``: the batch's :data:`FRAME_KEYS` of one frame (:meth:`coirl.model.planner.Planner.frame_inputs`).
    """

    def __init__(self, embed_dims: int = 256) -> None:
        super().__init__()
        D = embed_dims
        self.embed_dims = D
        self.agent_mlp = mlp([AGENT_FEATURES, D, D])
        c1, c2 = MAP_CHANNELS
        self.map_cnn = nn.Sequential(nn.Conv2d(1, c1, 3, 2, 1), nn.ReLU(inplace=True), nn.Conv2d(c1, c2, 3, 2, 1),
                                     nn.ReLU(inplace=True), nn.Conv2d(c2, D, 3, 2, 1))
        side = BEV_SIZE // MAP_POOL
        for _ in range(3):
            side = (side + 1) // 2
        self.map_tokens = side * side
        self.map_pos = nn.Parameter(torch.randn(self.map_tokens, D) * 0.02)
        self.ego_mlp = mlp([4, D, D])
        self.type_embed = nn.Parameter(torch.randn(3, D) * 0.02)  # agent, map, ego

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        """None: there is no image backbone (the optimiser's backbone group stays empty)."""
        return iter(())

    def forward(self, frame: Mapping[str, Tensor]) -> dict[str, Tensor]:
        boxes = frame["agent_boxes"]
        if boxes.dim() != 3 or boxes.shape[-1] != 5:
            raise ValueError(f"privileged perception: agent_boxes must be [B, A, 5], got {tuple(boxes.shape)}")
        b = boxes.shape[0]
        agents = self.agent_mlp(agent_features(boxes, frame["agent_fut_boxes"], frame["agent_fut_masks"],
                                               frame["agent_cls"]))
        bev = self.map_cnn(map_input(frame["drivable_bev"]).to(boxes.dtype))  # [B, D, 7, 7]
        road = bev.flatten(2).transpose(1, 2) + self.map_pos
        ego = self.ego_mlp((frame["ego_his_trajs"] / KEYFRAME_DT / SPEED_SCALE).flatten(1).to(boxes.dtype))[:, None]
        t = self.type_embed
        feats = torch.cat([agents + t[0], road + t[1], ego + t[2]], dim=1)
        present = torch.ones(b, self.map_tokens + 1, dtype=torch.bool, device=boxes.device)
        mask = ~torch.cat([frame["agent_valid"].bool(), present], dim=1)
        return {"feats": feats, "mask": mask}


class PrivilegedTokenizer(nn.Module):
    """One actor's tokens: ``forward(frames) -> [B, N_t, D]``, ``num_tokens`` learned queries
    (x 0.02) reading ``frames["feats"]`` (padding ``frames["mask"]``) through DETR decoder layers."""

    def __init__(self, embed_dims: int, num_tokens: int, num_heads: int, ffn_dims: int, dropout: float,
                 num_layers: int = 1) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_tokens, embed_dims) * 0.02)
        self.layers = query_decoder(embed_dims, num_heads, ffn_dims, dropout, num_layers)

    @property
    def num_tokens(self) -> int:
        return int(self.queries.shape[0])

    @staticmethod
    def exchange_names() -> tuple[str, ...]:
        """Its submodules the competition exchanges between the actors."""
        return ("queries", "layers")

    def forward(self, frames: Mapping[str, Tensor]) -> Tensor:
        return decode_queries(self.layers, self.queries, frames["feats"], memory_mask=frames["mask"])
