"""Ego size, boxes and agent masks: the one geometry of rewards, metrics, world and sim.

Rewards (:mod:`coirl.rewards`), planning metrics (:mod:`coirl.metrics`), the synthetic
world (:mod:`coirl.datamodules.synth`) and the closed loop (:mod:`coirl.sim`) all take the ego
footprint, the box corners, the overlap tests and the collision agents from here.

Frame and box convention (``coirl.datamodules.schema``): the current keyframe's
lidar frame, x right, y forward, metres.  A box is ``(x, y, length, width, yaw)``
with ``yaw`` the angle of the length axis from +x, counter-clockwise, so a box
heading straight ahead has ``yaw = pi / 2``.  The world and sim use the same
convention in global coordinates.

Two overlap tests, for two kinds of callers:

- :func:`boxes_overlap` (torch, batched, float32, device-agnostic, no Python
  loops over batch dimensions) on ``[..., 5]`` boxes: rewards and metrics.
  Touching policy: boxes are closed sets, so touching boxes (a separating gap of
  exactly 0) *overlap*, as in python-fcl; a gap larger than :data:`OVERLAP_EPS`
  (1e-6 m, about the float32 spacing at 10 m, so "touching" means "within float32
  rounding") separates them.  A 5 cm gap is always "no overlap".  Cross-checked
  against python-fcl on random and near-touching pairs (gaps down to 0.1 mm):
  identical answers.
- :func:`quads_overlap` (numpy, float64) on corner arrays ``[..., 4, 2]`` of
  :func:`box_corners`, with an optional margin: the world's spawner and expert
  checks, and the closed-loop metrics that hold the expert to the same test.

The ST-P3 raster collision check of the metrics (OpenCV 4.7 / scikit-image
semantics, numpy, CPU) lives in :mod:`coirl.metrics.raster`; it is a protocol, not
geometry, and deliberately differs from the exact test here.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from coirl.datamodules.schema import AGENT_HUMAN, AGENT_VEHICLE, BEV_RANGE, BEV_RES, BEV_SIZE

#: Separating-axis tolerance in metres: the boxes are disjoint iff the gap on
#: some axis exceeds this value.
OVERLAP_EPS: float = 1e-6

#: nuScenes ego footprint (Renault Zoe) of the VAD / ST-P3 evaluation protocol, metres.
EGO_LENGTH: float = 4.084
EGO_WIDTH: float = 1.85
#: The ego box's centre lies this far ahead of the LIDAR_TOP origin (the protocol's 0.5 m).
EGO_FORWARD_OFFSET: float = 0.5
#: The ego's height (the synthetic world's cuboid; the protocols are 2D).
EGO_HEIGHT: float = 1.56

#: Which agents a collision check uses (:func:`agent_mask`).
COLLISION_AGENTS: tuple[str, ...] = ("metric", "vehicle_human", "all")


def box_corners(x, y, yaw, length, width):
    """Corners of oriented rectangles, counter-clockwise; torch in, torch out, else numpy.

    Args:
        x, y: box centres, ``[...]`` (broadcastable with the others, scalars too).
        yaw: angle of the length axis from +x, radians.
        length: extent along the yaw axis; width: extent across it.

    Returns:
        ``[..., 4, 2]`` corners in the order front-left, rear-left, rear-right,
        front-right (front = +length direction, left = +width direction): a
        ``Tensor`` (the first tensor argument's dtype and device) if any argument
        is one, else a float64 ``np.ndarray``.
    """
    args = (x, y, yaw, length, width)
    ref = next((a for a in args if isinstance(a, Tensor)), None)
    if ref is not None:
        x, y, yaw, length, width = torch.broadcast_tensors(
            *(torch.as_tensor(a, dtype=ref.dtype, device=ref.device) for a in args))
        sign_l, sign_w = ref.new_tensor([1.0, -1.0, -1.0, 1.0]), ref.new_tensor([1.0, 1.0, -1.0, -1.0])
        stack = torch.stack
    else:
        x, y, yaw, length, width = np.broadcast_arrays(*(np.asarray(a, float) for a in args))
        sign_l, sign_w = np.array([1.0, -1.0, -1.0, 1.0]), np.array([1.0, 1.0, -1.0, -1.0])
        stack = np.stack
    c, s = (yaw.cos(), yaw.sin()) if ref is not None else (np.cos(yaw), np.sin(yaw))
    c, s = c[..., None], s[..., None]
    u = (length / 2)[..., None] * sign_l  # [..., 4] offsets along the length axis
    v = (width / 2)[..., None] * sign_w  # [..., 4] offsets along the width axis
    return stack([x[..., None] + c * u - s * v, y[..., None] + s * u + c * v], -1)


def quads_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Separating-axis test for convex quads ``a``, ``b`` ``[..., 4, 2]`` (numpy) -> bool ``[...]``.

    The quads overlap unless their projections on one of the 8 edge normals are
    more than ``margin`` apart (so touching quads overlap; ``margin > 0`` also
    lets quads up to that gap count as overlapping).
    """
    sep = np.zeros(np.broadcast_shapes(a.shape[:-2], b.shape[:-2]), bool)
    for poly in (a, b):
        e = np.roll(poly, -1, axis=-2) - poly
        axes = np.stack([-e[..., 1], e[..., 0]], axis=-1)
        axes = axes / np.maximum(np.linalg.norm(axes, axis=-1, keepdims=True), 1e-9)
        for k in range(4):
            ax = axes[..., k:k + 1, :]
            pa = (a * ax).sum(-1)
            pb = (b * ax).sum(-1)
            sep |= (pa.max(-1) + margin < pb.min(-1)) | (pb.max(-1) + margin < pa.min(-1))
    return ~sep


def _sat_separated_cols(
    dx: Tensor, dy: Tensor, ca: Tensor, sa: Tensor, hla: Tensor, hwa: Tensor, cb: Tensor, sb: Tensor, hlb: Tensor, hwb: Tensor, eps: float
) -> Tensor:
    """True where one of the four separating axes separates the boxes (``dx, dy`` = b - a centres; broadcasting)."""
    cos_d = (ca * cb + sa * sb).abs()  # |u_a . u_b| = |v_a . v_b|
    sin_d = (sa * cb - ca * sb).abs()  # |u_a . v_b| = |v_a . u_b|
    sep = (dx * ca + dy * sa).abs() - (hla + hlb * cos_d + hwb * sin_d) > eps
    sep = sep | ((dy * ca - dx * sa).abs() - (hwa + hlb * sin_d + hwb * cos_d) > eps)
    sep = sep | ((dx * cb + dy * sb).abs() - (hlb + hla * cos_d + hwa * sin_d) > eps)
    sep = sep | ((dy * cb - dx * sb).abs() - (hwb + hla * sin_d + hwa * cos_d) > eps)
    return sep


def _sat_separated(a: Tensor, b: Tensor, eps: float) -> Tensor:
    """Dense SAT on broadcast boxes ``a [..., 5]``, ``b [..., 5]``."""
    return _sat_separated_cols(
        b[..., 0] - a[..., 0], b[..., 1] - a[..., 1],
        torch.cos(a[..., 4]), torch.sin(a[..., 4]), 0.5 * a[..., 2], 0.5 * a[..., 3],
        torch.cos(b[..., 4]), torch.sin(b[..., 4]), 0.5 * b[..., 2], 0.5 * b[..., 3],
        eps,
    )


def _box_table(boxes: Tensor, ndim: int) -> tuple[Tensor, tuple[int, ...]]:
    """Per-box SAT quantities as a table ``[N, 6]`` (x, y, cos, sin, l/2, w/2) and, for each of the
    ``ndim`` broadcast dims, the row stride of that dim (0 where the boxes broadcast along it)."""
    lead = (1,) * (ndim - (boxes.dim() - 1)) + tuple(boxes.shape[:-1])
    c, s = torch.cos(boxes[..., 4]), torch.sin(boxes[..., 4])
    table = torch.stack([boxes[..., 0], boxes[..., 1], c, s, 0.5 * boxes[..., 2], 0.5 * boxes[..., 3]], -1).reshape(-1, 6)
    strides, acc = [], 1
    for size in reversed(lead):
        strides.append(acc if size > 1 else 0)
        acc *= size
    return table, tuple(reversed(strides))


def _overlap_prefiltered(a: Tensor, b: Tensor, eps: float) -> Tensor:
    """:func:`boxes_overlap` with a circle prefilter; the SAT runs on the near pairs only.

    A pair can only overlap if its centre distance is at most the sum of the
    circumscribed radii; the bound used is ``max(r_a) + r_b`` (conservative,
    so exact, and it keeps the full-shape work to five tensor ops).
    """
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    reach = 0.5 * torch.hypot(a[..., 2], a[..., 3]).amax() + 0.5 * torch.hypot(b[..., 2], b[..., 3]) + eps
    dist2 = dx * dx
    dist2.addcmul_(dy, dy)
    near = dist2 <= reach * reach
    out = torch.zeros_like(near)
    idx = near.nonzero(as_tuple=True)
    if idx[0].numel() == 0:
        return out
    rows = []
    for boxes in (a, b):
        table, strides = _box_table(boxes, near.dim())
        flat = torch.zeros_like(idx[0])
        for i, st in zip(idx, strides):
            if st:
                flat = flat + i * st
        rows.append(table.index_select(0, flat))
    ta, tb = rows
    sep = _sat_separated_cols(tb[:, 0] - ta[:, 0], tb[:, 1] - ta[:, 1], ta[:, 2], ta[:, 3], ta[:, 4], ta[:, 5], tb[:, 2], tb[:, 3], tb[:, 4], tb[:, 5], eps)
    return out.index_put_(idx, ~sep)


def boxes_overlap(a: Tensor, b: Tensor, eps: float = OVERLAP_EPS, prefilter: bool | None = None) -> Tensor:
    """Exact oriented-rectangle overlap by the separating axis theorem.

    For two rectangles the candidate separating axes are the two edge normals
    of each box.  On box ``a``'s length axis ``u_a`` the test is
    ``|d . u_a| <= l_a/2 + l_b/2 |cos D| + w_b/2 |sin D|`` (``d`` the centre
    offset, ``D`` the yaw difference), and likewise on the other three axes.

    Args:
        a: ``[..., 5]`` boxes ``(x, y, length, width, yaw)``.
        b: ``[..., 5]`` boxes, broadcastable against ``a``'s leading dims.
        eps: gap (metres) up to which boxes still count as touching, i.e.
            overlapping; see the module docstring.
        prefilter: first discard pairs whose circumscribed circles are apart
            (exact, just faster when few pairs are close), then run the SAT on
            the remaining pairs only.  ``None``: on for CPU tensors, off
            elsewhere (the boolean indexing would synchronise a GPU).

    Returns:
        ``bool [...]`` True where the closed rectangles intersect.
    """
    if a.shape[-1] != 5 or b.shape[-1] != 5:
        raise ValueError(
            f"boxes_overlap: boxes must be [..., 5] (x, y, length, width, yaw), got {tuple(a.shape)} and {tuple(b.shape)}"
        )
    if prefilter is None:
        prefilter = a.device.type == "cpu" and b.device.type == "cpu"
    if prefilter and max(a.dim(), b.dim()) > 1 and a.numel() > 0 and b.numel() > 0:
        return _overlap_prefiltered(a, b, eps)
    return ~_sat_separated(a, b, eps)


def position_errors(pred: Tensor, expert: Tensor) -> Tensor:
    """``[..., n]`` Euclidean error of the cumulative positions of two per-step
    displacement sequences ``[..., n, 2]`` (the planning metric's L2)."""
    return (pred.cumsum(dim=-2) - expert.cumsum(dim=-2)).norm(dim=-1)


def plan_headings(displacements: Tensor, still_eps: float = 1e-2) -> Tensor:
    """Heading of each planned step, ``atan2(dy, dx)`` of its displacement.

    Steps whose displacement is shorter than ``still_eps`` metres keep the
    previous step's heading; before any moving step the heading is +y
    (``pi / 2``), the ego's heading at the current frame.

    Args:
        displacements: ``[..., n, 2]`` per-step displacements.
        still_eps: minimal step length (m) that defines a heading.

    Returns:
        ``[..., n]`` headings in radians.
    """
    raw = torch.atan2(displacements[..., 1], displacements[..., 0])
    moving = displacements.norm(dim=-1) > still_eps
    n = displacements.shape[-2]
    steps = torch.arange(n, device=displacements.device).expand_as(raw)
    last = torch.where(moving, steps, torch.full_like(steps, -1)).cummax(dim=-1).values
    held = raw.gather(-1, last.clamp(min=0))
    return torch.where(last >= 0, held, torch.full_like(raw, math.pi / 2))


def ego_boxes_from_plan(
    positions: Tensor,
    displacements: Tensor,
    length: float = EGO_LENGTH,
    width: float = EGO_WIDTH,
    forward_offset: float = EGO_FORWARD_OFFSET,
    oriented: bool = True,
    still_eps: float = 1e-2,
) -> Tensor:
    """The ego box at every planned waypoint.

    Args:
        positions: ``[..., n, 2]`` cumulative waypoint positions (lidar frame).
        displacements: ``[..., n, 2]`` per-step displacements (defines heading).
        length, width: ego footprint (m).
        forward_offset: the box centre lies this far ahead of the waypoint,
            along the heading (the lidar sits behind the box centre).
        oriented: True: yaw = planned heading (:func:`plan_headings`); False:
            yaw = pi / 2 always (the metric's unrotated box).
        still_eps: see :func:`plan_headings`.

    Returns:
        ``[..., n, 5]`` boxes ``(x, y, length, width, yaw)``.
    """
    if positions.shape != displacements.shape or positions.shape[-1] != 2:
        raise ValueError(
            f"ego_boxes_from_plan: positions and displacements must both be [..., n, 2], got "
            f"{tuple(positions.shape)} and {tuple(displacements.shape)}"
        )
    if oriented:
        yaw = plan_headings(displacements, still_eps)
    else:
        yaw = torch.full_like(positions[..., 0], math.pi / 2)
    cx = positions[..., 0] + forward_offset * torch.cos(yaw)
    cy = positions[..., 1] + forward_offset * torch.sin(yaw)
    return torch.stack(
        [cx, cy, torch.full_like(cx, length), torch.full_like(cx, width), yaw], dim=-1
    )


def box_sample_points(boxes: Tensor, per_edge: int = 3) -> Tensor:
    """Points on a box's outline plus its centre, for map look-ups.

    Args:
        boxes: ``[..., 5]`` boxes.
        per_edge: points per edge counting both corners (>= 2); 3 gives the
            corners and edge midpoints.

    Returns:
        ``[..., 4 * (per_edge - 1) + 1, 2]`` points: the outline points, then
        the centre.
    """
    if per_edge < 2:
        raise ValueError(f"box_sample_points: per_edge (RewardConfig.map_samples) must be >= 2, got {per_edge}")
    corners = box_corners(boxes[..., 0], boxes[..., 1], boxes[..., 4], boxes[..., 2], boxes[..., 3])  # [..., 4, 2]
    nxt = corners.roll(-1, dims=-2)
    frac = torch.arange(per_edge - 1, device=boxes.device, dtype=boxes.dtype) / (per_edge - 1)
    edge = corners[..., :, None, :] + frac[:, None] * (nxt - corners)[..., :, None, :]  # [..., 4, k-1, 2]
    edge = edge.flatten(-3, -2)
    return torch.cat([edge, boxes[..., None, :2]], dim=-2)


def points_in_bev(points: Tensor, bev: Tensor) -> Tensor:
    """Look up points in a per-sample BEV raster.

    Raster convention (schema): ``col = floor(2x + 100)``, ``row = floor(100 -
    2y)``.  Points outside the 100 m x 100 m window count as *not* drivable.

    Args:
        points: ``[B, ..., 2]`` points; the leading dim indexes ``bev``.
        bev: ``[B, 200, 200]`` bool raster (e.g. ``batch['drivable_bev']``).

    Returns:
        ``bool [B, ...]`` raster value at each point (False outside).
    """
    if bev.dim() != 3 or bev.shape[1:] != (BEV_SIZE, BEV_SIZE):
        raise ValueError(f"points_in_bev: bev (drivable_bev) must be [B, {BEV_SIZE}, {BEV_SIZE}], got {tuple(bev.shape)}")
    if points.shape[0] != bev.shape[0] or points.shape[-1] != 2:
        raise ValueError(
            f"points_in_bev: points must be [B, ..., 2] with B = {bev.shape[0]}, got {tuple(points.shape)}"
        )
    b = points.shape[0]
    flat = points.reshape(b, -1, 2)
    col = torch.floor((flat[..., 0] + BEV_RANGE) / BEV_RES)
    row = torch.floor((BEV_RANGE - flat[..., 1]) / BEV_RES)
    inside = (col >= 0) & (col < BEV_SIZE) & (row >= 0) & (row < BEV_SIZE)
    idx = (row.clamp(0, BEV_SIZE - 1) * BEV_SIZE + col.clamp(0, BEV_SIZE - 1)).long()
    vals = bev.reshape(b, -1).bool().gather(1, idx)
    return (vals & inside).reshape(points.shape[:-1])


def agent_mask(batch: dict, agents: str = "metric") -> Tensor:
    """``bool [B, A, n]``: the agents, and their future steps, that a collision check uses.

    Always: the agent exists (``agent_valid``) and has a box at step t
    (``agent_fut_masks``).  ``agents``:

    - ``"metric"``: the planning metric's agents (the VAD / ST-P3 evaluation
      protocol): ``agent_eval_mask`` (lidar + radar points > 0, centre within the
      15 x 30 m evaluation range at T) and class vehicle or human.  The
      release's reward and competition score use the same set.
    - ``"vehicle_human"``: every vehicle and human, no range or points filter.
    - ``"all"``: every agent, barriers and cones included.
    """
    if agents not in COLLISION_AGENTS:
        raise ValueError(f"agent_mask: agents (RewardConfig.collision_agents) must be one of {COLLISION_AGENTS}, got {agents!r}")
    keys = ("agent_valid", "agent_fut_masks") + {"metric": ("agent_cls", "agent_eval_mask"), "vehicle_human": ("agent_cls",), "all": ()}[agents]
    missing = [k for k in keys if k not in batch]
    if missing:
        raise KeyError(f"agent_mask(agents={agents!r}): batch is missing {missing} (see coirl.datamodules.schema)")
    keep = batch["agent_valid"].bool()
    if agents != "all":
        cls = batch["agent_cls"]
        keep = keep & ((cls == AGENT_VEHICLE) | (cls == AGENT_HUMAN))
    if agents == "metric":
        keep = keep & batch["agent_eval_mask"].bool()
    return keep[..., None] & (batch["agent_fut_masks"] > 0)
