"""Per-step rewards of sampled trajectories (paper section 3.3, eq. 3.3).

Reward of step t (the project's decision: exact box overlap and a map term where the
authors' release uses the ST-P3 raster check and a range box):

    r_t = imitation_t x collision_t x map_t x range_t x ego_fut_masks_t

with every factor optional (:class:`RewardConfig`).

- imitation_t = exp(-||p_t - p_t^e||) on cumulative positions (the release),
  or on per-step displacements (the paper's eq. 3.3 on actions).
- collision_t = 1 - [the ego box at step t overlaps the future box at step t
  of an agent of ``collision_agents``]: exact SAT of the box rotated to the planned heading
  (``collision_box="oriented"``, default), of the unrotated box (``"metric"``: yaw = pi / 2,
  the metric's box), or the ST-P3 raster of the planning metric (``"raster"``: the release's
  reward, numpy on the CPU).  With ``collision_needs_fut_valid`` (the release) a sample whose
  future is incomplete (``fut_valid_flag`` False) is not checked: its collision term is 1.  By default
  (``"metric"``) the agents are the planning metric's, which are the ones the
  release's reward uses: vehicles and humans with lidar + radar points, centre
  within |x| <= 15 m, |y| <= 30 m at T (the release's training pipeline keeps
  the boxes of the 10 detection classes in that range with points, and its
  raster draws vehicles and humans only); barriers and cones do not count.
  Steps where the expert's own box collides count as collision-free
  (``ignore_expert_collisions``).
- map_t: sample points of the oriented ego box (corners, edge points, centre)
  looked up in ``drivable_bev``; the *fraction* of points on drivable cells
  (``map_reduce="fraction"``, default: a graded signal for the group-relative
  advantages), or 1 only if every point is drivable (``map_reduce="all"``).
  Points outside the 100 m BEV window count as off-road.  Steps where the
  expert's own box has a point off the drivable area count as on-road
  (``ignore_expert_off_road``, the counterpart of ``ignore_expert_collisions``:
  where the expert drives off the rasterised drivable area, the map, not the
  driving, is what is wrong, so the plan is not penalised for following it).
- range_t: the release's ``in_range``: 0 for the whole trajectory if any of its
  first ``range_steps`` waypoints leaves |x| <= range_x, |y| <= range_y.

How the collision term enters (``collision_mode``): ``"multiply"`` (the paper, eq. 3.3: r_t =
r_col x r_imi x ...): a collision zeroes the step's reward, so it costs what the imitation factor
is worth there, which fades with the horizon (a collision at step 5-6, where the position error
is metres, costs ~0.01); ``"penalty"``: r_t = r_imi x ... - ``collision_penalty`` x [collision]:
a collision costs the same at every step.

The individual terms are returned unmasked; only ``'reward'`` carries the mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from coirl.config import UserError
from coirl.geometry import (COLLISION_AGENTS, EGO_FORWARD_OFFSET, EGO_LENGTH, EGO_WIDTH, agent_mask, box_sample_points,
                            boxes_overlap, ego_boxes_from_plan, points_in_bev)
from coirl.rewards.pdm import pdm_rewards

_BOX_HEIGHT: float = 2.0  # fcl boxes are 3D: same height and z, so the test reduces to 2D


@dataclass
class RewardConfig:
    """Which reward terms are on and how they are computed (see module docstring).

    ``kind``: ``"product"`` (default, the paper's eq. 3.3: the terms below) or ``"pdm"`` (the
    closed-loop PDM score of :mod:`coirl.rewards.pdm`, with the ``ego_*`` sizes, ``map_samples``
    and ``pdm_agents``, the agents its collision and TTC checks use; the other fields are unused).
    """

    kind: str = "product"  # "product" (paper eq. 3.3) or "pdm" (closed-loop score, coirl.rewards.pdm)
    pdm_agents: str = "all"  # kind pdm: the agents of nc / ttc ("all": the sim's, barriers and cones at half penalty)
    imitation: bool = True
    imitation_on: str = "position"  # "position" (release) or "displacement" (paper eq. 3.3)
    collision: bool = True
    collision_box: str = "oriented"  # "oriented" (planned heading), "metric" (unrotated, yaw = pi/2), "raster" (ST-P3)
    collision_needs_fut_valid: bool = False  # the release: no collision check where fut_valid_flag is False
    collision_mode: str = "multiply"  # "multiply" (paper) or "penalty" (additive, the same cost at every step)
    collision_penalty: float = 1.0  # the penalty of a collided step with collision_mode "penalty"
    collision_agents: str = "metric"  # "metric" (release), "vehicle_human" (no range / points filter), "all" (+ barriers, cones)
    map: bool = True
    map_samples: int = 3  # points per box edge, corners included; plus the centre
    map_reduce: str = "fraction"  # "fraction" of points on-road, or "all" (1 iff every point on-road)
    range_box: bool = False
    range_x: float = 15.0
    range_y: float = 30.0
    range_steps: int = 4
    ignore_expert_collisions: bool = True
    ignore_expert_off_road: bool = True  # map term 1 where the expert's box leaves the drivable area
    ego_length: float = EGO_LENGTH
    ego_width: float = EGO_WIDTH
    ego_forward_offset: float = EGO_FORWARD_OFFSET
    backend: str = "torch"  # "torch" (batched) or "fcl" (python-fcl reference loop, CPU, slow)

    def __post_init__(self) -> None:
        checks = {
            "kind": (self.kind, ("product", "pdm")),
            "pdm_agents": (self.pdm_agents, COLLISION_AGENTS),
            "imitation_on": (self.imitation_on, ("position", "displacement")),
            "collision_box": (self.collision_box, ("oriented", "metric", "raster")),
            "collision_agents": (self.collision_agents, COLLISION_AGENTS),
            "map_reduce": (self.map_reduce, ("fraction", "all")),
            "collision_mode": (self.collision_mode, ("multiply", "penalty")),
            "backend": (self.backend, ("torch", "fcl")),
        }
        for name, (value, allowed) in checks.items():
            if value not in allowed:
                raise UserError(f"model.reward.{name} must be one of {allowed}, got {value!r}")
        if self.map_samples < 2:
            raise UserError(f"model.reward.map_samples must be >= 2 (corners included), got {self.map_samples}")
        if self.range_steps < 1:
            raise UserError(f"model.reward.range_steps must be >= 1, got {self.range_steps}")


def _require(batch: dict, keys: tuple[str, ...], where: str) -> None:
    missing = [k for k in keys if k not in batch]
    if missing:
        raise KeyError(f"{where}: batch is missing {missing} (see coirl.datamodules.schema)")


def _box_to_fcl(box: np.ndarray):
    import fcl

    c, s = float(np.cos(box[4])), float(np.sin(box[4]))
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    tf = fcl.Transform(rot, np.array([float(box[0]), float(box[1]), _BOX_HEIGHT / 2]))
    return fcl.CollisionObject(fcl.Box(float(box[2]), float(box[3]), _BOX_HEIGHT), tf)


def boxes_overlap_fcl(a: Tensor, b: Tensor, active: Tensor | None = None) -> Tensor:
    """Reference oriented-box overlap with python-fcl (CPU loop; for cross-checks).

    Each 2D box becomes an ``fcl.Box(length, width, 2 m)`` at z = 1 m rotated
    about z by its yaw; fcl counts touching boxes as colliding, like
    :func:`coirl.geometry.boxes_overlap`.  One fcl object is built per
    input box (not per pair), then ``fcl.collide`` runs on every broadcast pair.

    Args:
        a: ``[..., 5]`` boxes; b: ``[..., 5]`` boxes broadcastable against ``a``.
        active: optional bool mask of the broadcast shape; pairs where it is
            False are skipped and reported as False.

    Returns:
        ``bool [...]`` on ``a``'s device.
    """
    import fcl

    shape = torch.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    a_np = a.detach().double().cpu().reshape(-1, 5).numpy()
    b_np = b.detach().double().cpu().reshape(-1, 5).numpy()
    ia = torch.arange(a_np.shape[0]).reshape(a.shape[:-1]).expand(shape).reshape(-1).tolist()
    ib = torch.arange(b_np.shape[0]).reshape(b.shape[:-1]).expand(shape).reshape(-1).tolist()
    act = [True] * len(ia) if active is None else active.expand(shape).reshape(-1).tolist()
    objs_a = [_box_to_fcl(x) for x in a_np]
    objs_b = [_box_to_fcl(x) for x in b_np]
    request = fcl.CollisionRequest()
    out = [False] * len(ia)
    for k, (i, j, on) in enumerate(zip(ia, ib, act)):
        if on:
            out[k] = fcl.collide(objs_a[i], objs_b[j], request, fcl.CollisionResult()) > 0
    return torch.tensor(out, dtype=torch.bool, device=a.device).reshape(shape)


def collision_flags(ego_boxes: Tensor, agent_boxes: Tensor, agent_valid: Tensor, backend: str = "torch") -> Tensor:
    """Whether each ego box overlaps any valid agent box at the same step.

    Args:
        ego_boxes: ``[B, M, n, 5]`` ego boxes of M trajectories.
        agent_boxes: ``[B, A, n, 5]`` agent future boxes.
        agent_valid: ``bool [B, A, n]``.
        backend: "torch" (batched SAT) or "fcl" (reference loop).

    Returns:
        ``bool [B, M, n]``.
    """
    ego = ego_boxes[:, :, None]  # [B, M, 1, n, 5]
    agents = agent_boxes[:, None]  # [B, 1, A, n, 5]
    valid = agent_valid[:, None]  # [B, 1, A, n]
    if backend == "fcl":
        hit = boxes_overlap_fcl(ego, agents, active=valid)
    else:
        hit = boxes_overlap(ego, agents) & valid
    return hit.any(dim=2)


def raster_hits(pos: Tensor, pos_e: Tensor, boxes: Tensor, valid: Tensor, cfg: RewardConfig) -> tuple[Tensor, Tensor]:
    """The ST-P3 raster check (:mod:`coirl.metrics.raster`, the release's reward): whether the
    unrotated ego footprint at each waypoint of ``pos [B, M, n, 2]`` and of the expert's
    ``pos_e [B, n, 2]`` hits an agent box of ``boxes [B, A, n, 5]`` drawn where ``valid [B, A, n]``.
    Returns ``bool [B, M, n]`` and ``bool [B, 1, n]`` on ``pos``'s device (numpy on the CPU)."""
    from coirl.metrics.raster import ego_footprint_cells, rasterize_agents, raster_collisions

    footprint = ego_footprint_cells(cfg.ego_length, cfg.ego_width, cfg.ego_forward_offset)
    occ = rasterize_agents(boxes.detach().float().cpu().numpy(), valid.cpu().numpy())
    hit = raster_collisions(pos.detach().float().cpu().numpy(), occ, footprint)
    hit_e = raster_collisions(pos_e.detach().float().cpu().numpy(), occ, footprint)[:, None]
    return torch.from_numpy(hit).to(pos.device), torch.from_numpy(hit_e).to(pos.device)


def collision_term(traj: Tensor, pos: Tensor, expert: Tensor, pos_e: Tensor, batch: dict, cfg: RewardConfig) -> Tensor:
    """``1 - [collision]`` per step ``[B, M, n]`` of the plans ``traj``/``pos [B, M, n, 2]`` (the
    expert's ``expert``/``pos_e [B, n, 2]``), as :class:`RewardConfig` says (module docstring)."""
    _require(batch, ("agent_fut_boxes",), "compute_rewards (collision term)")
    valid = agent_mask(batch, cfg.collision_agents).to(traj.device)
    if cfg.collision_box == "raster":
        hit, hit_e = raster_hits(pos, pos_e, batch["agent_fut_boxes"], valid, cfg)
    else:
        ego_kw = dict(length=cfg.ego_length, width=cfg.ego_width, forward_offset=cfg.ego_forward_offset,
                      oriented=cfg.collision_box == "oriented")
        agents = batch["agent_fut_boxes"].to(traj)
        hit = collision_flags(ego_boxes_from_plan(pos, traj, **ego_kw), agents, valid, cfg.backend)
        hit_e = (collision_flags(ego_boxes_from_plan(pos_e[:, None], expert[:, None], **ego_kw), agents, valid,
                                 cfg.backend) if cfg.ignore_expert_collisions else None)
    if cfg.ignore_expert_collisions:
        hit = hit & ~hit_e  # [B, M, n]
    if cfg.collision_needs_fut_valid:
        _require(batch, ("fut_valid_flag",), "compute_rewards (collision_needs_fut_valid)")
        hit = hit & batch["fut_valid_flag"].bool().to(hit.device)[:, None, None]
    return 1.0 - hit.to(traj.dtype)


def compute_rewards(traj: Tensor, batch: dict, cfg: RewardConfig | None = None) -> dict[str, Tensor]:
    """Per-step rewards of M candidate trajectories (paper section 3.3).

    Args:
        traj: ``[B, M, n, 2]`` per-step displacements of M trajectories.
        batch: the schema batch; uses ``ego_fut_trajs``, ``ego_fut_masks`` and,
            per enabled term, ``agent_fut_boxes``, ``agent_fut_masks``,
            ``agent_valid`` (collision) and ``drivable_bev`` (map).
        cfg: the reward configuration (default :class:`RewardConfig`).

    Returns:
        dict of ``[B, M, n]`` float tensors: ``'reward'`` (masked product) and
        each enabled term among ``'imitation'``, ``'collision'``, ``'map'``,
        ``'range'`` (unmasked); with ``cfg.kind == "pdm"``, the PDMS spread over the
        logged steps and the sub-scores ``nc``, ``dac``, ``ep``, ``ttc``, ``comfort``,
        ``pdms`` (:func:`coirl.rewards.pdm.pdm_rewards`).
    """
    cfg = cfg or RewardConfig()
    _require(batch, ("ego_fut_trajs", "ego_fut_masks"), "compute_rewards")
    if traj.dim() != 4 or traj.shape[-1] != 2:
        raise ValueError(f"compute_rewards: traj must be [B, M, n, 2] displacements, got {tuple(traj.shape)}")
    expert = batch["ego_fut_trajs"].to(traj)
    if expert.shape != (traj.shape[0], traj.shape[2], 2):
        raise ValueError(
            f"compute_rewards: ego_fut_trajs {tuple(expert.shape)} does not match traj {tuple(traj.shape)} (want [B, n, 2])"
        )
    if cfg.kind == "pdm":
        _require(batch, ("agent_fut_boxes", "agent_fut_masks", "agent_valid", "agent_cls", "drivable_bev"),
                 "compute_rewards (model.reward.kind pdm)")
        return pdm_rewards(traj, batch, cfg)
    mask = batch["ego_fut_masks"].to(traj)
    pos = traj.cumsum(dim=-2)  # [B, M, n, 2]
    pos_e = expert.cumsum(dim=-2)  # [B, n, 2]
    terms: dict[str, Tensor] = {}

    if cfg.imitation:
        if cfg.imitation_on == "position":
            err = (pos - pos_e[:, None]).norm(dim=-1)
        else:
            err = (traj - expert[:, None]).norm(dim=-1)
        terms["imitation"] = torch.exp(-err)

    ego_kw = dict(length=cfg.ego_length, width=cfg.ego_width, forward_offset=cfg.ego_forward_offset)
    if cfg.collision:
        terms["collision"] = collision_term(traj, pos, expert, pos_e, batch, cfg)

    if cfg.map:
        _require(batch, ("drivable_bev",), "compute_rewards (map term)")
        bev = batch["drivable_bev"].to(traj.device)
        ego = ego_boxes_from_plan(pos, traj, oriented=True, **ego_kw)
        on_road = points_in_bev(box_sample_points(ego, cfg.map_samples), bev)  # [B, M, n, P]
        if cfg.map_reduce == "fraction":
            term = on_road.to(traj.dtype).mean(dim=-1)
        else:
            term = on_road.all(dim=-1).to(traj.dtype)
        if cfg.ignore_expert_off_road:
            ego_e = ego_boxes_from_plan(pos_e[:, None], expert[:, None], oriented=True, **ego_kw)
            expert_off = ~points_in_bev(box_sample_points(ego_e, cfg.map_samples), bev).all(dim=-1)  # [B, 1, n]
            term = torch.where(expert_off, torch.ones_like(term), term)
        terms["map"] = term

    if cfg.range_box:
        head = pos[..., : cfg.range_steps, :]
        inside = (head[..., 0].abs() <= cfg.range_x) & (head[..., 1].abs() <= cfg.range_y)
        terms["range"] = inside.all(dim=-1, keepdim=True).to(traj.dtype).expand_as(pos[..., 0])

    reward = mask[:, None].expand_as(pos[..., 0]).clone()
    for name, value in terms.items():
        if not (name == "collision" and cfg.collision_mode == "penalty"):
            reward = reward * value
    if "collision" in terms and cfg.collision_mode == "penalty":
        reward = reward - cfg.collision_penalty * (1.0 - terms["collision"]) * mask[:, None]
    return {"reward": reward, **terms}
