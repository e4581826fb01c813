"""Agents and the shared longitudinal driver (IDM with privileged yielding).

Every moving road user follows a fixed geometric :class:`~coirl.datamodules.synth.world.Path`
and only chooses its acceleration.  Movers are simulated one after another in
priority order: each one knows the full trajectories of the movers before it
and (a) follows with IDM whoever is on its corridor ahead heading its way, and
(b) treats as a wall any other road user that will occupy its corridor within
its look-ahead horizon (yielding at crossings, to pedestrians, to oncoming
traffic when turning).  Pedestrians come first and ignore vehicles.
Acceleration is bounded to [-b_max, a_max] and yaw rate by the path speed
envelope ``v <= omega_max / |kappa|``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from coirl.datamodules.synth.world import Path, _wrap

DT = 0.1  # s, simulation step (keyframes every 5 steps = 2 Hz); also the closed loop's control step
STEPS_PER_KEYFRAME = 5  # simulation steps per keyframe (10 Hz simulation, 2 Hz keyframes)
KEYFRAME_US = 500_000  # microseconds between keyframes (2 Hz)
SCENE_SLOT_US = 100_000_000  # microseconds between the first timestamps of consecutive scenes
A_LAT = 2.5  # m/s^2, lateral acceleration in curves
OMEGA_MAX = 0.7  # rad/s, yaw-rate bound of vehicles
B_MAX = 7.0  # m/s^2, hardest braking of every driver (the closed loop's ego included)

SIZES: dict[str, tuple[float, float, float]] = {  # category -> (length, width, height)
    "vehicle.car": (4.6, 1.9, 1.65),
    "vehicle.truck": (7.5, 2.4, 3.1),
    "vehicle.bus.rigid": (11.0, 2.8, 3.3),
    "vehicle.bicycle": (1.8, 0.6, 1.5),
    "human.pedestrian.adult": (0.7, 0.65, 1.75),
    "human.pedestrian.child": (0.5, 0.45, 1.2),
    "movable_object.barrier": (0.5, 2.0, 1.0),
    "movable_object.trafficcone": (0.4, 0.4, 0.8),
}


@dataclass
class Mover:
    """One road user.  ``path`` is None for static objects (pose ``xy``, ``yaw``)."""

    name: str
    category: str
    size: tuple[float, float, float]  # length, width, height
    path: Path | None = None
    s0: float = 0.0
    v0: float = 0.0
    v_des: float = 0.0
    xy: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    a_max: float = 1.6
    b_comf: float = 2.2
    horizon: float = 6.0  # s, how far ahead others must be yielded to
    seen_horizon: float = 6.0  # s, how far ahead OTHERS see this mover (short = sudden)
    headway: float = 1.3
    gap0: float = 2.5
    hard_brake: tuple[float, float] | None = None  # (start s, hold s after stopping)
    start_time: float = 0.0  # pedestrians wait until then
    parked: bool = False
    is_ped: bool = False
    tags: list[str] = field(default_factory=list)


@dataclass
class States:
    """Simulated states of road users at :data:`DT`: box centre x, y, yaw, speed v, arc length s
    on the path, presence; ``[N]`` each for one road user (:class:`Traj`), ``[A, N]`` for ``A``
    road users at once."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    s: np.ndarray
    present: np.ndarray


@dataclass
class Traj(States):
    """One road user's simulated states (``[N]`` each), its size and how far ahead others see it."""

    size: tuple[float, float, float]
    horizon_steps: int

    @property
    def n(self) -> int:
        return len(self.x)


def static_traj(m: Mover, n: int) -> Traj:
    z = np.zeros(n)
    return Traj(z + m.xy[0], z + m.xy[1], z + m.yaw, z, z, np.ones(n, bool), m.size,
                int(round(m.seen_horizon / DT)))


def walk_traj(m: Mover, n: int) -> Traj:
    """Pedestrian: constant speed along its path after ``start_time``; stands at the end."""
    t = np.arange(n) * DT
    s = m.s0 + m.v_des * np.clip(t - m.start_time, 0.0, None)
    s = np.minimum(s, m.path.length)
    x, y, yaw = m.path.pose(s)
    v = np.gradient(s, DT)
    return Traj(x, y, yaw, v, s, np.ones(n, bool), m.size, int(round(m.seen_horizon / DT)))


def speed_envelope(path: Path, v_des: float, b: float) -> np.ndarray:
    """Per-sample speed bound [J]: curve limits (A_LAT, OMEGA_MAX) braked back at ``b``."""
    k = np.abs(path.kappa)
    k = np.maximum.reduce([k, np.roll(k, 1), np.roll(k, -1)])
    vc = np.minimum(np.sqrt(A_LAT / np.maximum(k, 1e-6)), OMEGA_MAX / np.maximum(k, 1e-6))
    env = np.minimum(vc, v_des)
    ds = np.diff(path.s)
    for j in range(len(env) - 2, -1, -1):
        env[j] = min(env[j], math.sqrt(env[j + 1] ** 2 + 2 * b * ds[j]))
    return env


def corridor_occupancy(path: Path, me_width: float, other: Traj, step: int = 2):
    """Where ``other`` sits on ``path``'s corridor.

    Returns (occ [N, J] bool, aligned [N, J] bool) over path samples ``path.xy[::step]``:
    occ when the sample lies in the other's box grown by half my width (+0.6 m)
    laterally and 0.8 m longitudinally (1 m both for pedestrians); aligned when the other heads along the path.
    """
    P = path.xy[::step]
    py = path.yaw[::step]
    dx = P[None, :, 0] - other.x[:, None]
    dy = P[None, :, 1] - other.y[:, None]
    c, s = np.cos(other.yaw)[:, None], np.sin(other.yaw)[:, None]
    u = dx * c + dy * s
    v = -dx * s + dy * c
    L, W, _ = other.size
    if L < 1.0:
        m_lon, m_lat = 1.0, 1.0  # wider berth around pedestrians
    elif not other.v.any():
        m_lon, m_lat = 0.5, 0.25  # static objects are exactly where they are
    else:
        m_lon, m_lat = 0.8, 0.6
    occ = (np.abs(u) < L / 2 + m_lon) & (np.abs(v) < W / 2 + me_width / 2 + m_lat) & other.present[:, None]
    aligned = np.abs(_wrap(other.yaw[:, None] - py[None])) < 0.6
    return occ, aligned & occ


def drive(m: Mover, others: list[Traj], n: int, log: list | None = None) -> Traj:
    """Simulate mover ``m`` for ``n`` steps given the trajectories of higher-priority ``others``.

    ``log``, if given, collects ``(step, other index, 'leader' | 'wall', gap)`` of binding obstacles.
    """
    path = m.path
    L, W, _ = m.size
    step = 2
    ss = path.s[::step]
    env = speed_envelope(path, m.v_des, m.b_comf)
    near = []
    for oi, o in enumerate(others):
        # cheap pre-filter: skip others that never come within 40 m of the path's bbox
        lo, hi = path.xy.min(0) - 40, path.xy.max(0) + 40
        if not np.any((o.x > lo[0]) & (o.x < hi[0]) & (o.y > lo[1]) & (o.y < hi[1])):
            continue
        occ, ali = corridor_occupancy(path, W, o, step)
        if occ.any():
            near.append((o, occ, ali, oi))
    s_arr, v_arr, pres = np.zeros(n), np.zeros(n), np.ones(n, bool)
    s, v = m.s0, m.v0
    braking_until = None
    sq = math.sqrt(m.a_max * m.b_comf)
    for t in range(n):
        s_arr[t], v_arr[t] = s, v
        if s >= path.length - L / 2:
            pres[t:] = False
            s_arr[t:] = s
            v_arr[t:] = 0.0
            break
        j_env = min(int(np.searchsorted(path.s, s)), len(env) - 1)
        v_free = max(env[j_env], 0.1)
        acc = m.a_max * (1 - (v / v_free) ** 4)
        j0 = int(np.searchsorted(ss, s + L / 2 - 0.3))
        j1 = int(np.searchsorted(ss, s + 80.0))
        for o, occ, ali, oi in near:
            if j0 >= j1:
                break
            # leader now: aligned occupancy ahead
            row = occ[t, j0:j1]
            if row.any():
                j = j0 + int(np.argmax(row))
                if ali[t, j]:
                    gap = ss[j] - s - L / 2
                    dj = min(j * step, len(path.yaw) - 1)
                    vl = o.v[t] * math.cos(_wrap(o.yaw[t] - path.yaw[dj]))
                    sstar = m.gap0 + max(0.0, v * m.headway + v * (v - vl) / (2 * sq))
                    a_l = m.a_max * (1 - (v / v_free) ** 4 - (sstar / max(gap, 0.1)) ** 2)
                    if log is not None and a_l < acc:
                        log.append((t, oi, "leader", gap))
                    acc = min(acc, a_l)
                    continue
            hs = min(o.horizon_steps, int(round(m.horizon / DT)), n - t - 1)
            if hs <= 0 and not row.any():
                continue
            block = occ[t:t + hs + 1, j0:j1] & ~ali[t:t + hs + 1, j0:j1]
            cols = block.any(axis=0)
            if cols.any():
                # time windows: ignore points the other leaves before I can reach them, and
                # points I clear (at my current speed, 2 s margin) before it arrives
                tau_in = np.argmax(block, axis=0) * DT
                tau_out = (block.shape[0] - 1 - np.argmax(block[::-1], axis=0)) * DT
                dist = ss[j0:j1] - s - L / 2
                t_min = (-v + np.sqrt(v * v + 2 * m.a_max * np.maximum(dist, 0.0))) / m.a_max
                t_clear = (dist + L + 1.0) / max(v, 0.1)
                gone = tau_out + 0.7 < t_min
                before = (v > 2.0) & (t_clear + 2.0 < tau_in)
                cols &= ~gone & ~before
            if cols.any():
                j = j0 + int(np.argmax(cols))
                gap = ss[j] - s - L / 2
                sstar = m.gap0 * 0.6 + max(0.0, v * m.headway * 0.8 + v * v / (2 * sq))
                a_w = m.a_max * (1 - (v / v_free) ** 4 - (sstar / max(gap, 0.1)) ** 2)
                if log is not None and a_w < acc:
                    log.append((t, oi, "wall", gap))
                acc = min(acc, a_w)
        if m.hard_brake is not None:
            t0, hold = m.hard_brake
            if t * DT >= t0 and braking_until is None:
                braking_until = -1.0
            if braking_until is not None and braking_until < 0:
                acc = -6.0
                if v <= 0.05:
                    braking_until = t * DT + hold
            elif braking_until is not None and t * DT < braking_until:
                acc = min(acc, 0.0)
        acc = float(np.clip(acc, -B_MAX, m.a_max))
        v_new = max(v + acc * DT, 0.0)
        s += 0.5 * (v + v_new) * DT
        v = v_new
    px, py, pyaw = path.pose(s_arr)
    return Traj(px, py, pyaw, v_arr, s_arr, pres, m.size, int(round(m.seen_horizon / DT)))


def simulate(movers: list[Mover], n: int) -> list[Traj]:
    """Simulate ``movers`` in the given priority order (pedestrians and statics first)."""
    trajs: list[Traj] = []
    for m in movers:
        if m.path is None:
            trajs.append(static_traj(m, n))
        elif m.is_ped:
            trajs.append(walk_traj(m, n))
        else:
            trajs.append(drive(m, trajs, n))
    return trajs
