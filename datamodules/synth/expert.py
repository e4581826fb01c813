"""The expert ego driver and the checks it must pass.

The expert follows its route's lane path (with a lane-change detour to pass a
stalled vehicle where the road has a second lane in its direction), keeps the
road's speed limit and the curve envelope, follows leaders with IDM, and
yields (stops before the conflict point) to pedestrians on crossings and to
vehicles that will cross its corridor (:func:`coirl.datamodules.synth.traffic.drive`).

The ego box is the evaluation protocol's 4.084 m x 1.85 m (:data:`coirl.geometry.EGO_LENGTH`, ``EGO_WIDTH``),
centred :data:`~coirl.datamodules.synth.frames.EGO_BOX_OFFSET` m ahead of the
ego-frame origin; the simulated state is that box centre.
"""

from __future__ import annotations

import numpy as np
import shapely

from coirl.datamodules.synth.traffic import DT, Mover, Traj
from coirl.datamodules.synth.world import Path
from coirl.geometry import EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH, box_corners, quads_overlap

DRIVABLE_TOLERANCE = 0.05  # m: the ego box may leave the drivable area by this much


class ExpertError(RuntimeError):
    """The expert overlapped an agent or left the drivable area."""


def lane_change_path(base: Path, s_start: float, s_len: float, delta: float,
                     s_back: float | None = None, back_len: float = 20.0, start_offset: float = 0.0) -> Path:
    """``base`` shifted laterally: ``start_offset`` -> ``delta`` over [s_start, s_start + s_len],
    and back to 0 over [s_back, s_back + back_len] when ``s_back`` is given (smoothstep ramps)."""

    def ramp(s, a, L):
        z = np.clip((s - a) / L, 0, 1)
        return z * z * (3 - 2 * z)

    s = base.s
    d = start_offset + (delta - start_offset) * ramp(s, s_start, s_len)
    if s_back is not None:
        d = d * (1 - ramp(s, s_back, back_len))
    return base.offset(d)


def ego_mover(path: Path, s0: float, v0: float, v_limit: float) -> Mover:
    """The expert as a :class:`Mover` (comfortable IDM, 6 s yielding horizon)."""
    return Mover("ego", "vehicle.car", (EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT), path=path, s0=s0, v0=v0,
                 v_des=v_limit, a_max=1.8, b_comf=2.5, horizon=6.0, headway=1.4, gap0=3.0)


def verify_expert(ego: Traj, agents: list[Traj], drivable, every: int = 1) -> list[str]:
    """Problems of the expert trajectory (empty = fine).

    Checks, at every ``every``-th step where the ego exists: no overlap of the ego
    box with any present agent box (separating axes), and the ego box inside the
    drivable area (:data:`DRIVABLE_TOLERANCE`).
    """
    idx = np.nonzero(ego.present)[0][::every]
    if len(idx) == 0:
        return ["ego: not present at any step"]
    eb = box_corners(ego.x[idx], ego.y[idx], ego.yaw[idx], EGO_LENGTH, EGO_WIDTH)  # [T, 4, 2]
    problems = []
    for k, a in enumerate(agents):
        ab = box_corners(a.x[idx], a.y[idx], a.yaw[idx], a.size[0], a.size[1])
        hit = quads_overlap(eb, ab) & a.present[idx]
        if hit.any():
            t = int(idx[np.argmax(hit)])
            problems.append(f"ego overlaps agent {k} at t={t * DT:.1f}s")
    polys = shapely.polygons(eb)
    inside = shapely.contains(drivable.buffer(DRIVABLE_TOLERANCE), polys)
    if not inside.all():
        t = int(idx[np.argmin(inside)])
        problems.append(f"ego leaves the drivable area at t={t * DT:.1f}s")
    return problems


def kinematics_ok(tr: Traj, a_bound: float = 7.5, omega_bound: float = 1.0) -> bool:
    """Bounded longitudinal acceleration and yaw rate over the present steps."""
    m = tr.present
    if m.sum() < 3:
        return True
    acc = np.abs(np.diff(tr.v[m])) / DT
    om = np.abs(np.angle(np.exp(1j * np.diff(tr.yaw[m])))) / DT
    return bool(acc.max() <= a_bound and om.max() <= omega_bound)
