"""Open-loop planning metrics: L2 and collision rate at 1/2/3 s (the VAD / ST-P3 evaluation protocol).

Two collision protocols:

- ``"raster"`` (default, comparable with published numbers): the ST-P3 / VAD
  BEV raster check of :mod:`coirl.metrics.raster`, on CPU / numpy.
- ``"exact"``: exact oriented-box SAT (:func:`coirl.geometry.boxes_overlap`)
  of the metric's ego box (4.084 x 1.85 m, centre 0.5 m ahead of the waypoint,
  *unrotated*: yaw = pi / 2, like the raster's box) against the same agent
  boxes, on the input's device.

Both use the same agents: ``agent_eval_mask`` (and ``agent_valid``, and class
vehicle or human), at each future step only where ``agent_fut_masks`` is 1.
The expert's waypoints are tested the same way; a step where the expert
collides counts 0 for the plan (it stays in the denominator).  Only samples
with ``fut_valid_flag`` count; dataset values are means of per-sample values.
"""

from __future__ import annotations

import torch
import torchmetrics
from torch import Tensor

from coirl.geometry import (EGO_FORWARD_OFFSET, EGO_LENGTH, EGO_WIDTH, agent_mask, boxes_overlap, ego_boxes_from_plan,
                            position_errors)
from coirl.metrics.raster import ego_footprint_cells, rasterize_agents, raster_collisions

HORIZONS_S: tuple[int, ...] = (1, 2, 3)
STEPS_PER_S: int = 2
_FOOTPRINT = ego_footprint_cells(EGO_LENGTH, EGO_WIDTH, EGO_FORWARD_OFFSET)
_PROTOCOLS = ("raster", "exact")
_AVERAGINGS = ("stp3", "uniad")


def eval_agent_mask(batch: dict) -> Tensor:
    """``bool [B, A, n]``: the agents the collision metric uses, per future step
    (:func:`coirl.geometry.agent_mask` ``"metric"``, shared with the reward)."""
    for key in ("agent_eval_mask", "agent_valid", "agent_cls", "agent_fut_masks", "agent_fut_boxes"):
        if key not in batch:
            raise KeyError(f"planning metrics: batch is missing {key!r} (see coirl.datamodules.schema)")
    return agent_mask(batch, "metric")


def _collisions_raster(positions: Tensor, positions_e: Tensor, boxes: Tensor, active: Tensor) -> tuple[Tensor, Tensor]:
    occ = rasterize_agents(boxes.detach().float().cpu().numpy(), active.cpu().numpy())
    plan = raster_collisions(positions.detach().float().cpu().numpy(), occ, _FOOTPRINT)
    expert = raster_collisions(positions_e.detach().float().cpu().numpy(), occ, _FOOTPRINT)
    dev = positions.device
    return torch.from_numpy(plan).to(dev), torch.from_numpy(expert).to(dev)


def _collisions_exact(pred: Tensor, positions: Tensor, gt: Tensor, positions_e: Tensor, boxes: Tensor, active: Tensor) -> tuple[Tensor, Tensor]:
    boxes = boxes.to(positions)

    def hits(pos: Tensor, disp: Tensor) -> Tensor:
        ego = ego_boxes_from_plan(pos, disp, EGO_LENGTH, EGO_WIDTH, EGO_FORWARD_OFFSET, oriented=False)  # [B, n, 5]
        return (boxes_overlap(ego[:, None], boxes) & active).any(dim=1)

    return hits(positions, pred), hits(positions_e, gt)


def planning_errors(pred: Tensor, batch: dict, protocol: str = "raster") -> dict[str, Tensor]:
    """Per-sample, per-step planning errors.

    Args:
        pred: ``[B, n, 2]`` predicted per-step displacements.
        batch: the schema batch (``ego_fut_trajs``, ``fut_valid_flag`` and the
            agent fields of :func:`eval_agent_mask`).
        protocol: ``"raster"`` or ``"exact"`` (module docstring).

    Returns:
        ``'l2'`` ``[B, n]`` Euclidean error of cumulative positions;
        ``'col'`` ``[B, n]`` float 1 where the plan collides and the expert does
        not; ``'valid'`` ``bool [B]`` (``fut_valid_flag``).
    """
    if protocol not in _PROTOCOLS:
        raise ValueError(f"planning_errors: protocol must be one of {_PROTOCOLS}, got {protocol!r}")
    for key in ("ego_fut_trajs", "fut_valid_flag"):
        if key not in batch:
            raise KeyError(f"planning_errors: batch is missing {key!r} (see coirl.datamodules.schema)")
    gt = batch["ego_fut_trajs"].to(pred)
    if pred.dim() != 3 or pred.shape != gt.shape:
        raise ValueError(f"planning_errors: pred must be [B, n, 2] like ego_fut_trajs {tuple(gt.shape)}, got {tuple(pred.shape)}")
    positions, positions_e = pred.cumsum(dim=1), gt.cumsum(dim=1)
    l2 = position_errors(pred, gt)
    active = eval_agent_mask(batch).to(pred.device)
    boxes = batch["agent_fut_boxes"]
    if protocol == "raster":
        plan_hit, expert_hit = _collisions_raster(positions, positions_e, boxes, active)
    else:
        plan_hit, expert_hit = _collisions_exact(pred, positions, gt, positions_e, boxes.to(pred.device), active)
    col = (plan_hit & ~expert_hit).to(pred.dtype)
    return {"l2": l2.detach(), "col": col, "valid": batch["fut_valid_flag"].bool().to(pred.device)}


def horizon_average(per_step: Tensor, averaging: str = "stp3") -> Tensor:
    """Values at the 1/2/3 s horizons.

    Args:
        per_step: ``[B, n]`` per-step values (n >= 6 at 0.5 s per step).
        averaging: ``"stp3"``: mean over steps 1..2k (ST-P3 / VAD, default);
            ``"uniad"``: the value at step 2k.

    Returns:
        ``[B, 3]`` values at 1 s, 2 s, 3 s.
    """
    if averaging not in _AVERAGINGS:
        raise ValueError(f"horizon_average: averaging must be one of {_AVERAGINGS}, got {averaging!r}")
    n_need = STEPS_PER_S * HORIZONS_S[-1]
    if per_step.shape[-1] < n_need:
        raise ValueError(f"horizon_average: need >= {n_need} steps for the 3 s horizon, got {per_step.shape[-1]}")
    out = []
    for k in HORIZONS_S:
        steps = STEPS_PER_S * k
        out.append(per_step[..., :steps].mean(dim=-1) if averaging == "stp3" else per_step[..., steps - 1])
    return torch.stack(out, dim=-1)


class PlanningMetrics(torchmetrics.Metric):
    """L2 (m) and collision rate (%) at 1/2/3 s, their averages and L2 x Col.

    States are per-step sums over valid samples plus a sample count, all
    ``dist_reduce_fx="sum"``, so DDP reduction (and :meth:`merge_state`) is a
    plain sum; both averagings are linear in the per-step means.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = False

    def __init__(self, protocol: str = "raster", averaging: str = "stp3", prefix: str = "", n_future: int = 6, **kwargs) -> None:
        super().__init__(**kwargs)
        if protocol not in _PROTOCOLS:
            raise ValueError(f"PlanningMetrics: protocol must be one of {_PROTOCOLS}, got {protocol!r}")
        if averaging not in _AVERAGINGS:
            raise ValueError(f"PlanningMetrics: averaging must be one of {_AVERAGINGS}, got {averaging!r}")
        self.protocol, self.averaging, self.prefix, self.n_future = protocol, averaging, prefix, n_future
        self.add_state("l2_sum", default=torch.zeros(n_future), dist_reduce_fx="sum")
        self.add_state("col_sum", default=torch.zeros(n_future), dist_reduce_fx="sum")
        self.add_state("count", default=torch.zeros(()), dist_reduce_fx="sum")

    def update(self, pred: Tensor, batch: dict, errors: dict[str, Tensor] | None = None) -> None:
        """Accumulate a batch: ``pred`` ``[B, n, 2]`` predicted displacements; ``errors``: this
        metric's :func:`planning_errors` of ``pred`` when the caller already has them."""
        if pred.shape[1] != self.n_future:
            raise ValueError(f"PlanningMetrics.update: pred has {pred.shape[1]} steps, metric built for n_future={self.n_future}")
        err = planning_errors(pred, batch, self.protocol) if errors is None else errors
        w = err["valid"].to(self.l2_sum.dtype)[:, None]
        self.l2_sum += (err["l2"].to(self.l2_sum) * w).sum(dim=0)
        self.col_sum += (err["col"].to(self.col_sum) * w).sum(dim=0)
        self.count += w.sum()

    def compute(self) -> dict[str, Tensor]:
        """Dataset metrics (zeros with ``count == 0`` before any valid sample)."""
        n = self.count.clamp(min=1.0)
        l2 = horizon_average((self.l2_sum / n)[None], self.averaging)[0]
        col = 100.0 * horizon_average((self.col_sum / n)[None], self.averaging)[0]
        p = self.prefix
        out = {f"{p}L2_{k}s": l2[i] for i, k in enumerate(HORIZONS_S)}
        out[f"{p}L2_avg"] = l2.mean()
        out.update({f"{p}Col_{k}s": col[i] for i, k in enumerate(HORIZONS_S)})
        out[f"{p}Col_avg"] = col.mean()
        out[f"{p}L2xCol"] = l2.mean() * col.mean()
        # per step pair (steps 1-2, 3-4, 5-6: 0-1 s, 1-1.5 s ... the half-horizons, not averaged
        # from step 1): where along the horizon the errors and collisions are
        for a in range(0, self.n_future - 1, 2):
            pair = f"{a + 1}{a + 2}"
            out[f"{p}L2_steps{pair}"] = (self.l2_sum[a:a + 2] / n).mean()
            out[f"{p}Col_steps{pair}"] = 100.0 * (self.col_sum[a:a + 2] / n).mean()
        out[f"{p}count"] = self.count.clone()
        return out
