"""The closed-loop score as a reward (``model.reward.kind: pdm``): the PDM score of each sampled
trajectory over the 3 s planning horizon, batched torch on the training device.

The sub-scores are those of ``coirl sim`` (:mod:`coirl.sim.metrics`), with the thresholds,
comfort bounds and formula of :mod:`coirl.pdm` (one definition, imported by both), adapted to the
planning horizon: the ego's states ``s_0 .. s_n`` at 0, 0.5, ..., 3 s (n = 6 keyframe steps)
against the *logged* agents' future boxes ``agent_fut_boxes`` (at steps 1..n) and the map
``drivable_bev``.

Ego state at step i (lidar frame T, the schema's box convention):

- position ``p_i`` = cumulative sum of the plan's displacements (``p_0 = 0``);
- heading ``yaw_i`` = :func:`coirl.geometry.plan_headings` of the displacements
  ``[h, d_1, .., d_n]`` (``h`` the last logged past displacement ``ego_his_trajs[:, -1]``, so
  ``yaw_0`` is the logged heading; a still step keeps the previous heading);
- speed ``v_i = |d_i| / 0.5 s`` (``v_0 = |h| / 0.5 s``);
- the ego box (``ego_length x ego_width``) centred ``ego_forward_offset`` ahead along ``yaw_i``
  (the sim's box: :data:`~coirl.datamodules.synth.frames.EGO_BOX_OFFSET` ahead of the rear axle).

Sub-scores per trajectory ``[B, M]`` (the sim's, step by step):

- nc: every agent the ego box overlaps at a step 1..n (exact SAT, :func:`coirl.geometry.boxes_overlap`),
  at its first contact at fault iff ``v >= STOPPED_SPEED`` and the agent's centre is not behind
  the ego box's rear edge; 0 for an at-fault collision with a road user, 0.5 with static objects
  only (``AGENT_OTHER``: barriers, cones; the sim's ``movable_object.*``), else 1;
- dac: 1 iff every sample point of the ego box (:func:`coirl.geometry.box_sample_points`) is on
  ``drivable_bev`` at every step 1..n (the raster stands in for the sim's polygon);
- ep: progress of the ego box centre along the expert's box-centre path (the logged future,
  ``ego_fut_trajs``, the route the expert took) at the last logged step, over the expert's,
  clipped to [0, 1]; 1 when the expert moves less than ``MIN_EXPERT_PROGRESS``;
- ttc: 0 iff at some step 1..n the moving ego, projected at ``v_i`` along ``yaw_i``, overlaps an
  agent projected at its own speed (its box centre's displacement over the previous 0.5 s step;
  the next step's at step 1) along its yaw within ``TTC_HORIZON``; agents already overlapping or
  behind the rear edge are left out;
- comfort: the :data:`coirl.pdm.COMFORT` bounds on ``v_0..v_n`` and ``yaw_0..yaw_n`` sampled every
  0.5 s (Savitzky-Golay, 7 samples = the whole 3 s, as a fixed matrix);
- pdms = ``nc * dac * (5 ep + 5 ttc + 2 comfort) / 12``.

Per step or per trajectory: the score is one number per trajectory; the reward *spreads* it
evenly over the logged steps, ``r_t = pdms * ego_fut_masks_t / sum_t ego_fut_masks_t``, so the
return (the sum, what GRPO-style methods z-score) is the PDMS itself, and PGGS's per-step groups
(returns of steps ``t <= i``) see ``(i + 1) / n`` of it instead of nothing before the last step,
which a last-step reward would give them.  Sub-scores are returned per trajectory, expanded to
``[B, M, n]`` like the other reward terms.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from coirl.datamodules.schema import AGENT_OTHER
from coirl.geometry import agent_mask, box_sample_points, boxes_overlap, plan_headings, points_in_bev
from coirl.pdm import (COMFORT, MIN_EXPERT_PROGRESS, MULTIPLIERS, STATIC_NC, STOPPED_SPEED, WEIGHTS, savgol_matrix,
                       ttc_offsets)

STEP_S: float = 0.5  # s between planned waypoints (2 Hz keyframes)


def ego_states(traj: Tensor, history: Tensor, forward_offset: float) -> dict[str, Tensor]:
    """The ego's states at 0, 0.5, .., 3 s of plans ``traj [B, M, n, 2]`` with last past displacement
    ``history [B, 2]``: ``pos``, ``centre [B, M, n + 1, 2]`` (lidar position, box centre), ``yaw``
    and ``v [B, M, n + 1]`` (module docstring)."""
    B, M, n, _ = traj.shape
    full = torch.cat([history[:, None, None].to(traj).expand(B, M, 1, 2), traj], dim=-2)  # [B, M, n + 1, 2]
    yaw = plan_headings(full)
    v = full.norm(dim=-1) / STEP_S
    pos = torch.cat([traj.new_zeros(B, M, 1, 2), traj.cumsum(dim=-2)], dim=-2)
    centre = pos + forward_offset * torch.stack([yaw.cos(), yaw.sin()], dim=-1)
    return {"pos": pos, "centre": centre, "yaw": yaw, "v": v}


def _boxes(centre: Tensor, yaw: Tensor, length: float, width: float) -> Tensor:
    """``[..., 5]`` boxes of centres ``[..., 2]`` and yaws ``[...]``."""
    return torch.cat([centre, torch.full_like(yaw, length)[..., None], torch.full_like(yaw, width)[..., None],
                      yaw[..., None]], dim=-1)


def agent_speeds(centres: Tensor, present: Tensor) -> Tensor:
    """``[B, A, n]`` agent speed (m/s): the box centre's displacement ``centres [B, A, n, 2]`` over the
    previous 0.5 s step (at step 1 the next step's), 0 where either step is absent (``present``)."""
    if centres.shape[2] < 2:
        return torch.zeros_like(centres[..., 0])
    step = (centres[:, :, 1:] - centres[:, :, :-1]).norm(dim=-1) / STEP_S  # [B, A, n - 1]
    step = step * (present[:, :, 1:] & present[:, :, :-1])
    return torch.cat([step[:, :, :1], step], dim=2)


def no_collision(ego: Tensor, yaw: Tensor, v: Tensor, agents: Tensor, present: Tensor, static: Tensor,
                 length: float) -> tuple[Tensor, Tensor, Tensor]:
    """nc ``[B, M]`` of ego boxes ``ego [B, M, n, 5]`` (yaw, speed ``[B, M, n]``) against agent boxes
    ``agents [B, A, n, 5]`` present where ``present [B, A, n]``, ``static [B, A]``; also the overlaps
    ``hit`` and the agents' longitudinal offsets ``u`` ``[B, M, A, n]`` (for the TTC)."""
    hit = boxes_overlap(ego[:, :, None], agents[:, None]) & present[:, None]  # [B, M, A, n]
    d = agents[:, None, ..., :2] - ego[:, :, None, ..., :2]
    u = d[..., 0] * yaw.cos()[:, :, None] + d[..., 1] * yaw.sin()[:, :, None]  # [B, M, A, n]
    fault_t = (v[:, :, None] >= STOPPED_SPEED) & (u >= -length / 2)
    first = hit.to(torch.uint8).argmax(dim=-1, keepdim=True)  # first contact
    fault = hit.any(-1) & fault_t.gather(-1, first)[..., 0]  # [B, M, A]
    road_user = (fault & ~static[:, None]).any(-1)
    static_only = (fault & static[:, None]).any(-1)
    one = torch.ones_like(v[..., 0])
    nc = torch.where(road_user, 0.0 * one, torch.where(static_only, STATIC_NC * one, one))
    return nc, hit, u


def time_to_collision(ego: Tensor, yaw: Tensor, v: Tensor, agents: Tensor, agent_v: Tensor, present: Tensor,
                      hit: Tensor, u: Tensor, length: float) -> Tensor:
    """ttc ``[B, M]``: 0 iff a step has a projected overlap within ``TTC_HORIZON`` (module docstring)."""
    tau = torch.as_tensor(ttc_offsets(), dtype=ego.dtype, device=ego.device)  # [k]
    ego_dir = torch.stack([yaw.cos(), yaw.sin()], -1)  # [B, M, n, 2]
    ego_c = ego[..., None, :2] + (v[..., None, None] * tau[:, None]) * ego_dir[..., None, :]  # [B, M, n, k, 2]
    ego_f = torch.cat([ego_c, ego[..., None, 2:].expand(*ego_c.shape[:-1], 3)], -1)
    a_dir = torch.stack([agents[..., 4].cos(), agents[..., 4].sin()], -1)  # [B, A, n, 2]
    a_c = agents[..., None, :2] + (agent_v[..., None, None] * tau[:, None]) * a_dir[..., None, :]  # [B, A, n, k, 2]
    a_f = torch.cat([a_c, agents[..., None, 2:].expand(*a_c.shape[:-1], 3)], -1)
    future = boxes_overlap(ego_f[:, :, None], a_f[:, None]).any(-1)  # [B, M, A, n]
    relevant = present[:, None] & ~hit & (u >= -length / 2)
    violation = (future & relevant).any(2) & (v >= STOPPED_SPEED)  # [B, M, n]
    return 1.0 - violation.any(-1).to(ego.dtype)


def _arclength(path: Tensor, s: Tensor, q: Tensor) -> Tensor:
    """Arc length ``[B, M]`` of the nearest point of the polylines ``path [B, J, 2]`` (arc lengths
    ``s [B, J]``) to the points ``q [B, M, 2]`` (the foot on the nearest segment, as the sim's
    :func:`coirl.sim.command.path_arclength`)."""
    a, ab = path[:, None, :-1], (path[:, 1:] - path[:, :-1])[:, None]  # [B, 1, J - 1, 2]
    L2 = (ab ** 2).sum(-1).clamp(min=1e-12)
    w = (((q[:, :, None] - a) * ab).sum(-1) / L2).clamp(0.0, 1.0)  # [B, M, J - 1]
    d2 = ((a + w[..., None] * ab - q[:, :, None]) ** 2).sum(-1)
    j = d2.argmin(-1, keepdim=True)
    s0, s1 = s[:, None, :-1].expand_as(w).gather(-1, j), s[:, None, 1:].expand_as(w).gather(-1, j)
    return (s0 + w.gather(-1, j) * (s1 - s0))[..., 0]


def ego_progress(centre: Tensor, expert_centre: Tensor, last: Tensor) -> Tensor:
    """ep ``[B, M]``: the ego box centre's progress ``centre [B, M, n + 1, 2]`` along the expert's box
    centre path ``expert_centre [B, n + 1, 2]`` from step 0 to step ``last [B]`` (the last logged one;
    the path held there), over the expert's."""
    n1 = expert_centre.shape[1]
    idx = torch.arange(n1, device=centre.device).clamp(max=last[:, None])  # [B, n + 1]
    path = expert_centre.gather(1, idx[..., None].expand(-1, -1, 2))
    s = torch.cat([path.new_zeros(path.shape[0], 1), (path[:, 1:] - path[:, :-1]).norm(dim=-1).cumsum(-1)], 1)
    end = centre.gather(2, last[:, None, None, None].expand(-1, centre.shape[1], 1, 2))[:, :, 0]
    ego = _arclength(path, s, end)  # the path starts at the ego's step-0 centre (the same logged pose): s = 0 there
    expert = s[:, -1:]
    ratio = (ego / expert.clamp(min=1e-9)).clamp(0.0, 1.0)
    return torch.where(expert < MIN_EXPERT_PROGRESS, torch.ones_like(ratio), ratio)


def _unwrap(yaw: Tensor) -> Tensor:
    """``numpy.unwrap`` along the last dim."""
    d = yaw.diff(dim=-1)
    d = torch.remainder(d + math.pi, 2 * math.pi) - math.pi
    return torch.cat([yaw[..., :1], yaw[..., :1] + d.cumsum(-1)], dim=-1)


def comfort(v: Tensor, yaw: Tensor) -> Tensor:
    """comfort ``[B, M]`` of speeds and headings ``[B, M, T]`` every 0.5 s: every
    :data:`coirl.pdm.COMFORT` bound holds (the sim's :func:`coirl.pdm.comfort_extremes`)."""
    T = v.shape[-1]

    def deriv(x: Tensor, k: int) -> Tensor:
        return x @ torch.as_tensor(savgol_matrix(T, k, STEP_S), dtype=x.dtype, device=x.device).T

    yaw = _unwrap(yaw)
    lon_a, lon_j, yaw_r, yaw_a = deriv(v, 1), deriv(v, 2), deriv(yaw, 1), deriv(yaw, 2)
    lat_a = v * yaw_r
    lat_j = torch.gradient(lat_a, spacing=STEP_S, dim=-1)[0]
    ext = {"min_lon_accel": lon_a.amin(-1), "max_lon_accel": lon_a.amax(-1),
           "max_abs_lat_accel": lat_a.abs().amax(-1), "max_abs_yaw_rate": yaw_r.abs().amax(-1),
           "max_abs_yaw_accel": yaw_a.abs().amax(-1), "max_abs_lon_jerk": lon_j.abs().amax(-1),
           "max_abs_mag_jerk": torch.hypot(lon_j, lat_j).amax(-1)}
    ok = torch.ones_like(v[..., 0], dtype=torch.bool)
    for k, b in COMFORT.items():
        ok = ok & (ext[k] >= b if k.startswith("min") else ext[k] <= b)
    return ok.to(v.dtype)


def pdm_subscores(traj: Tensor, batch: dict, cfg) -> dict[str, Tensor]:
    """Sub-scores and PDMS ``[B, M]`` of plans ``traj [B, M, n, 2]`` (module docstring); ``cfg`` a
    :class:`coirl.rewards.RewardConfig` (ego size, ``pdm_agents``, ``map_samples``)."""
    expert = batch["ego_fut_trajs"].to(traj)  # [B, n, 2]
    hist = batch["ego_his_trajs"][:, -1] if "ego_his_trajs" in batch else traj.new_zeros(traj.shape[0], 2)
    st = ego_states(traj, hist, cfg.ego_forward_offset)
    st_e = ego_states(expert[:, None], hist, cfg.ego_forward_offset)
    yaw, v = st["yaw"][..., 1:], st["v"][..., 1:]
    ego = _boxes(st["centre"][..., 1:, :], yaw, cfg.ego_length, cfg.ego_width)  # [B, M, n, 5]
    present = agent_mask(batch, cfg.pdm_agents).to(traj.device)
    agents = batch["agent_fut_boxes"].to(traj)
    static = (batch["agent_cls"] == AGENT_OTHER).to(traj.device)
    nc, hit, u = no_collision(ego, yaw, v, agents, present, static, cfg.ego_length)
    ttc = time_to_collision(ego, yaw, v, agents, agent_speeds(agents[..., :2], present), present, hit, u,
                            cfg.ego_length)
    on_road = points_in_bev(box_sample_points(ego, cfg.map_samples), batch["drivable_bev"].to(traj.device))
    dac = on_road.flatten(-2).all(-1).to(traj.dtype)
    last = batch["ego_fut_masks"].to(traj.device).gt(0).sum(-1).long()  # [B]: steps 1..last logged
    ep = ego_progress(st["centre"], st_e["centre"][:, 0], last)
    c = comfort(st["v"], st["yaw"])
    m = {"nc": nc, "dac": dac, "ep": ep, "ttc": ttc, "comfort": c}
    avg = sum(WEIGHTS[k] * m[k] for k in WEIGHTS) / sum(WEIGHTS.values())
    mult = torch.ones_like(nc)
    for k in MULTIPLIERS:
        mult = mult * m[k]
    m["pdms"] = mult * avg
    return m


def pdm_rewards(traj: Tensor, batch: dict, cfg) -> dict[str, Tensor]:
    """``model.reward.kind: pdm``: per-step rewards ``[B, M, n]``, the PDMS spread over the logged
    steps (module docstring), and each sub-score and ``pdms`` expanded to ``[B, M, n]``."""
    m = pdm_subscores(traj, batch, cfg)
    mask = batch["ego_fut_masks"].to(traj)[:, None]  # [B, 1, n]
    share = mask / mask.sum(-1, keepdim=True).clamp(min=1.0)
    n = traj.shape[2]
    return {"reward": m["pdms"][..., None] * share, **{k: x[..., None].expand(-1, -1, n) for k, x in m.items()}}
