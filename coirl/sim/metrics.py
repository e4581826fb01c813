"""Closed-loop metrics of one scene and their summary (formulas: ``docs/closed_loop.md``; the
thresholds, comfort bounds and score formula are :mod:`coirl.pdm`, shared with the training
reward of kind ``pdm``, :mod:`coirl.rewards.pdm`).

All terms are evaluated at 10 Hz over the closed-loop steps ``t0..t_end`` on the ego box
(``EGO_LENGTH x EGO_WIDTH``, centred ``EGO_BOX_OFFSET`` ahead of the rear axle) and the agents'
boxes (separating-axis overlap, :func:`coirl.geometry.quads_overlap`, the test
the world's expert passes).

==============  ========================================================================
nc              no at-fault collision: 1; at-fault with static objects only: 0.5; else 0
dac             drivable-area compliance: 1 iff the ego box stays inside the drivable area
                grown by :data:`DRIVABLE_TOLERANCE` (the expert's own check) at every step
ep              ego progress along the route / the expert's (clipped to [0, 1]; 1 when the
                expert moves less than :data:`MIN_EXPERT_PROGRESS`)
ttc             1 iff no step has a time-to-collision below :data:`TTC_HORIZON`
comfort         1 iff the ego's accelerations, jerks and yaw rates stay in :data:`COMFORT`
pdms            ``nc * dac * (5 ep + 5 ttc + 2 comfort) / 12`` (NAVSIM's PDM score form)
==============  ========================================================================
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from coirl.datamodules.synth.expert import DRIVABLE_TOLERANCE
from coirl.datamodules.synth.frames import centre_from_rear
from coirl.datamodules.synth.traffic import DT
from coirl.geometry import EGO_LENGTH, EGO_WIDTH, box_corners, quads_overlap
from coirl.pdm import (COMFORT, COMFORT_WINDOW, MIN_EXPERT_PROGRESS, MULTIPLIERS, STATIC_NC,  # noqa: F401
                       STOPPED_SPEED, TTC_HORIZON, TTC_STEP, WEIGHTS, comfort_extremes, is_comfortable, pdm_score,
                       ttc_offsets)
from coirl.pdm import savgol_derivative as _savgol
from coirl.sim.command import path_arclength
from coirl.sim.loop import SceneRun

STATIC_PREFIX = "movable_object."  # barriers, cones: the half-penalty class of nc
BEFORE_CONTACT_S = 1.0  # s: a collision's agent is also described this long before the contact
OFFROAD_KAPPA_WINDOW = 10.0  # m: the route's curvature at an off-road point is its largest |kappa| within +-this


def _ego_boxes(run: SceneRun, sl: slice) -> tuple[np.ndarray, ...]:
    """Ego box centre x, y, yaw, v ``[T]`` and corners ``[T, 4, 2]`` over the steps ``sl``."""
    e = run.ego[sl]
    cx, cy = np.array([centre_from_rear(*r[:3]) for r in e]).T
    return cx, cy, e[:, 2], e[:, 3], box_corners(cx, cy, e[:, 2], EGO_LENGTH, EGO_WIDTH)


def _relative(run: SceneRun, a: int, t: int) -> tuple[float, float, float]:
    """Agent ``a``'s box centre ``(forward m, left m)`` and heading (deg, wrapped to +-180) in the
    ego box centre's frame at step ``t``."""
    e = run.ego[t]
    cx, cy = centre_from_rear(*e[:3])
    dx, dy = run.tracks.x[a, t] - cx, run.tracks.y[a, t] - cy
    c, s = math.cos(e[2]), math.sin(e[2])
    return (float(c * dx + s * dy), float(-s * dx + c * dy),
            math.degrees(math.remainder(float(run.tracks.yaw[a, t] - e[2]), 2 * math.pi)))


def collisions(run: SceneRun) -> list[dict]:
    """Every agent the ego box overlaps, at its first contact: step, agent, category, ego speed,
    ``at_fault`` (the ego moves and the agent does not come from behind: its centre is not
    behind the ego box's rear edge), and what the failure taxonomy reads
    (:mod:`coirl.sim.benchmark`): the agent's speed and width, its position ``rel_lon_m`` (forward),
    ``rel_lat_m`` (left) and heading ``rel_heading_deg`` in the ego box's frame at the contact and
    ``before_*`` the same :data:`BEFORE_CONTACT_S` earlier (``before_step``: that step, or the
    closed loop's first, or the agent's first present step after it), whether it is a static
    object (no path: barriers, cones, parked and stalled cars) and a parked car, and its tags."""
    sl = slice(run.t0, run.t_end + 1)
    cx, cy, yaw, v, eb = _ego_boxes(run, sl)
    tr = run.tracks
    if tr.n_agents == 0:
        return []
    ab = box_corners(tr.x[:, sl], tr.y[:, sl], tr.yaw[:, sl], tr.size[:, 0:1], tr.size[:, 1:2])
    hit = quads_overlap(eb[None], ab) & tr.present[:, sl]
    out = []
    for a in np.flatnonzero(hit.any(1)):
        n = int(np.argmax(hit[a]))
        u = (tr.x[a, run.t0 + n] - cx[n]) * math.cos(yaw[n]) + (tr.y[a, run.t0 + n] - cy[n]) * math.sin(yaw[n])
        rear = u < -EGO_LENGTH / 2
        t = run.t0 + n
        lo = max(t - int(round(BEFORE_CONTACT_S / DT)), run.t0)
        tb = lo + int(np.argmax(tr.present[a, lo:t + 1]))
        lon, lat, dyaw = _relative(run, int(a), t)
        blon, blat, bdyaw = _relative(run, int(a), tb)
        mover = run.scene.movers[a] if a < len(run.scene.movers) else None
        out.append({"step": t, "time_s": round(t * DT, 2), "agent": int(a),
                    "category": tr.category[a], "ego_speed": float(v[n]), "from_behind": bool(rear),
                    "at_fault": bool(v[n] >= STOPPED_SPEED and not rear), "agent_speed": float(tr.v[a, t]),
                    "agent_width": float(tr.size[a, 1]),
                    "rel_lon_m": lon, "rel_lat_m": lat, "rel_heading_deg": dyaw, "before_step": tb,
                    "before_lon_m": blon, "before_lat_m": blat, "before_heading_deg": bdyaw,
                    "agent_static": bool(mover is not None and mover.path is None),
                    "agent_parked": bool(mover is not None and mover.parked),
                    "agent_tags": list(mover.tags) if mover is not None else []})
    return out


def no_collision_score(cols: list[dict]) -> float:
    """nc: 0 for an at-fault collision with a road user, 0.5 with static objects only, else 1."""
    fault = [c for c in cols if c["at_fault"]]
    if not fault:
        return 1.0
    return STATIC_NC if all(c["category"].startswith(STATIC_PREFIX) for c in fault) else 0.0


def drivable_inside(run: SceneRun) -> np.ndarray:
    """``[T]`` bool over the steps ``t0..t_end``: the ego box inside the drivable area (+ tolerance)."""
    *_, eb = _ego_boxes(run, slice(run.t0, run.t_end + 1))
    area = run.scene.world.drivable.buffer(DRIVABLE_TOLERANCE)
    return np.asarray(shapely.contains(area, shapely.polygons(eb)), bool)


def drivable_compliance(run: SceneRun, inside: np.ndarray | None = None) -> tuple[float, float]:
    """(dac, fraction of steps inside): the ego box inside the drivable area (+ tolerance);
    ``inside``: :func:`drivable_inside` when already computed."""
    inside = drivable_inside(run) if inside is None else inside
    return float(inside.all()), float(inside.mean())


def offroad_event(run: SceneRun, inside: np.ndarray) -> dict | None:
    """The first step the ego box is outside the drivable area (``inside [T]``, from
    :func:`drivable_inside`), or None: its step, the ego box centre's arc length along the route
    and distance from it (m, left positive), and the route's curvature there (the largest
    ``|kappa|`` within :data:`OFFROAD_KAPPA_WINDOW` m of that arc length, 1/m)."""
    if inside.all():
        return None
    t = run.t0 + int(np.argmin(inside))
    r = run.scene.route
    s, offset = route_position(run, t)
    near = np.abs(r.s - s) <= OFFROAD_KAPPA_WINDOW
    kappa = float(np.abs(r.kappa[near]).max()) if near.any() else float(abs(np.interp(s, r.s, r.kappa)))
    return {"step": t, "time_s": round(t * DT, 2), "route_s": s, "route_offset_m": offset, "route_abs_kappa": kappa}


RECOVERY_TIMES_S = (0.0, 1.0, 2.0, 3.0)


def route_position(run: SceneRun, t: int) -> tuple[float, float]:
    """The ego box centre at step ``t`` in the route's frame: its arc length ``s`` along the route
    (its projection) and its signed distance from the route there (m, left positive, across the
    route's heading)."""
    cx, cy = centre_from_rear(*run.ego[t, :3])
    r = run.scene.route
    s = float(path_arclength(r.xy, r.s, np.array([[cx, cy]]))[0])
    x, y, yaw = (float(v) for v in r.pose(s))
    return s, float(-math.sin(yaw) * (cx - x) + math.cos(yaw) * (cy - y))


def route_offset(run: SceneRun, t: int) -> float:
    """The ego box centre's signed distance from the route at step ``t`` (:func:`route_position`)."""
    return route_position(run, t)[1]


def recovery(run: SceneRun) -> dict:
    """Whether the planner steers back to the route from where it starts (a start offset's
    diagnostic): ``route_offsets_m``, the ego's :func:`route_offset` at :data:`RECOVERY_TIMES_S`
    after the start (clamped to the scene's end), and ``steered_back``: the offset 3 s in is at
    most half the start's (None when the start is within 0.1 m of the route)."""
    steps = [min(run.t0 + int(round(ts / DT)), run.t_end) for ts in RECOVERY_TIMES_S]
    offs = [route_offset(run, t) for t in steps]
    back = None if abs(offs[0]) < 0.1 else bool(abs(offs[-1]) <= 0.5 * abs(offs[0]))
    return {"route_offsets_m": offs, "steered_back": back}


def progress(run: SceneRun) -> tuple[float, float, float]:
    """(ep, ego progress m, expert progress m) along the route between ``t0`` and ``t_end``."""
    cx, cy, *_ = _ego_boxes(run, slice(run.t0, run.t_end + 1))
    r = run.scene.route
    s = path_arclength(r.xy, r.s, np.stack([cx[[0, -1]], cy[[0, -1]]], axis=1))
    ego = float(s[1] - s[0])
    exp = float(run.scene.expert.s[run.t_end] - run.scene.expert.s[run.t0])
    ep = 1.0 if exp < MIN_EXPERT_PROGRESS else float(np.clip(ego / exp, 0.0, 1.0))
    return ep, ego, exp


def ttc_violations(run: SceneRun) -> np.ndarray:
    """``[T]`` bool: steps where the moving ego, projected at constant speed and heading, would
    overlap an agent (projected at its own speed and heading) within :data:`TTC_HORIZON`; agents
    already overlapping and agents behind the ego's rear edge are left out."""
    sl = slice(run.t0, run.t_end + 1)
    cx, cy, yaw, v, eb = _ego_boxes(run, sl)
    tr = run.tracks
    T = len(cx)
    if tr.n_agents == 0:
        return np.zeros(T, bool)
    tau = ttc_offsets()  # [k]
    ex = cx[:, None] + v[:, None] * tau * np.cos(yaw)[:, None]
    ey = cy[:, None] + v[:, None] * tau * np.sin(yaw)[:, None]
    ef = box_corners(ex, ey, np.broadcast_to(yaw[:, None], ex.shape), EGO_LENGTH, EGO_WIDTH)  # [T, k, 4, 2]
    ax, ay, ayaw, av = tr.x[:, sl], tr.y[:, sl], tr.yaw[:, sl], tr.v[:, sl]
    fx = ax[..., None] + av[..., None] * tau * np.cos(ayaw)[..., None]  # [A, T, k]
    fy = ay[..., None] + av[..., None] * tau * np.sin(ayaw)[..., None]
    fyaw = np.broadcast_to(ayaw[..., None], fx.shape)
    af = box_corners(fx, fy, fyaw, tr.size[:, 0, None, None], tr.size[:, 1, None, None])  # [A, T, k, 4, 2]
    future = quads_overlap(ef[None], af).any(-1)  # [A, T]
    ab = box_corners(ax, ay, ayaw, tr.size[:, 0:1], tr.size[:, 1:2])
    now = quads_overlap(eb[None], ab)
    u = (ax - cx) * np.cos(yaw) + (ay - cy) * np.sin(yaw)
    relevant = tr.present[:, sl] & ~now & (u >= -EGO_LENGTH / 2)
    return (future & relevant).any(0) & (v >= STOPPED_SPEED)


def savgol_derivative(x: np.ndarray, deriv: int, window: int = COMFORT_WINDOW, order: int = 3,
                      dt: float = DT) -> np.ndarray:
    """:func:`coirl.pdm.savgol_derivative` at the sim's 10 Hz by default."""
    return _savgol(x, deriv, dt, window, order)


def comfort(run: SceneRun, dt: float = DT) -> tuple[float, dict[str, float]]:
    """(1 iff every :data:`COMFORT` bound holds at every step, the extreme values) from the ego's
    speed and heading sampled every ``dt`` s (Savitzky-Golay derivatives, window :data:`COMFORT_WINDOW`,
    order 3; :func:`coirl.pdm.comfort_extremes`)."""
    e = run.ego[run.t0:run.t_end + 1]
    ext = comfort_extremes(e[:, 3], np.unwrap(e[:, 2]), dt)
    return float(is_comfortable(ext)), ext


def scene_metrics(run: SceneRun) -> dict:
    """Every metric of one run (module docstring) plus its details."""
    cols = collisions(run)
    inside_steps = drivable_inside(run)
    dac, inside = drivable_compliance(run, inside_steps)
    ep, ego_m, exp_m = progress(run)
    ttc = ttc_violations(run)
    c, ext = comfort(run)
    m = {"nc": no_collision_score(cols), "dac": dac, "ep": ep, "ttc": float(not ttc.any()), "comfort": c}
    m["pdms"] = pdm_score(m)
    m.update({"collisions": len(cols), "at_fault_collisions": sum(c_["at_fault"] for c_ in cols),
              "drivable_fraction": inside, "progress_m": ego_m, "expert_progress_m": exp_m,
              "ttc_violation_steps": int(ttc.sum()), "comfort_extremes": ext, "collision_events": cols,
              "offroad": offroad_event(run, inside_steps), **recovery(run)})
    return m


SUMMARY_KEYS = ("nc", "dac", "ep", "ttc", "comfort", "pdms")


def summarise(per_scene: dict[str, dict]) -> dict:
    """Means over scenes of the scores, collision rates (share of scenes with any / at-fault
    collision) and totals (collision events, at-fault ones, progress)."""
    ms = list(per_scene.values())
    out = {k: float(np.mean([m[k] for m in ms])) for k in SUMMARY_KEYS}
    out["collision_rate"] = float(np.mean([m["collisions"] > 0 for m in ms]))
    out["at_fault_collision_rate"] = float(np.mean([m["at_fault_collisions"] > 0 for m in ms]))
    out["collisions"] = int(np.sum([m["collisions"] for m in ms]))  # totals over the scenes
    out["at_fault_collisions"] = int(np.sum([m["at_fault_collisions"] for m in ms]))
    out["progress_m"] = float(np.sum([m["progress_m"] for m in ms]))
    out["expert_progress_m"] = float(np.sum([m["expert_progress_m"] for m in ms]))
    out["scenes"] = len(ms)
    return out
