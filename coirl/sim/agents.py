"""The other road users in the closed loop: log replay or reactive.

``log``: every agent replays its logged trajectory (:func:`log_tracks`), whatever the ego
does (as nuPlan's open-loop agents).

``reactive``: vehicles (cars, trucks, buses, bicycles) keep their geometric paths but choose
their speed with the world's own longitudinal driver (:func:`coirl.datamodules.synth.traffic.drive`:
IDM following plus yielding to whoever will occupy the corridor ahead), re-run every 0.5 s from
their current state with the ego as the first, highest-priority road user (its constant-velocity
prediction over :data:`REACT_HORIZON_S`) and the other agents' current predictions; an agent is
never ahead of its log (``s <= s_log``), so the logged events (hard braking, yielding to the
other agents as logged) still happen. Pedestrians and static objects replay their logs (in the
world they ignore vehicles too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from coirl.datamodules.synth.traffic import DT, States, Traj, drive
from coirl.datamodules.synth.world import Path
from coirl.geometry import EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH

REACT_HORIZON_S = 4.0  # s, look-ahead of the reactive agents' re-planning (the world yields 6 s ahead; 4 s costs 2/3)
REACT_RANGE = 40.0  # m: a vehicle farther from the ego than this plus both speeds x the horizon keeps its log


@dataclass
class AgentTracks(States):
    """Agent states at 10 Hz over the scene's ``N`` steps, ``A`` agents (scene order): the world's
    :class:`States` stacked, ``[A, N]`` each (x, y, yaw, v, s float; present bool), with
    size ``[A, 3]`` (length, width, height) and category ``[A]``.
    """

    size: np.ndarray
    category: list[str]

    @property
    def n_agents(self) -> int:
        return len(self.category)


def log_tracks(agents: list[Traj], categories: list[str], n_steps: int) -> AgentTracks:
    """The logged trajectories as :class:`AgentTracks` (copies: the reactive mode writes into them)."""
    if not agents:
        z = np.zeros((0, n_steps))
        return AgentTracks(z, z.copy(), z.copy(), z.copy(), z.copy(), z.astype(bool), np.zeros((0, 3)), [])
    st = lambda k: np.stack([getattr(a, k) for a in agents]).astype(float)  # noqa: E731
    return AgentTracks(st("x"), st("y"), st("yaw"), st("v"), st("s"), np.stack([a.present for a in agents]),
                       np.asarray([a.size for a in agents], float), list(categories))


def ego_prediction(cx: float, cy: float, yaw: float, v: float, n: int) -> Traj:
    """Constant-velocity prediction of the ego box centre over ``n`` steps, as a :class:`Traj`."""
    t = np.arange(n) * DT
    d = v * t
    return Traj(cx + d * np.cos(yaw), cy + d * np.sin(yaw), np.full(n, yaw), np.full(n, v), d,
                np.ones(n, bool), (EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT), int(round(6.0 / DT)))


def _slice(tr: AgentTracks, i: int, t: int, n: int, horizon_steps: int) -> Traj:
    """Agent ``i``'s states from step ``t`` on, ``n`` steps (padded with the last step)."""
    idx = np.minimum(np.arange(t, t + n), tr.x.shape[1] - 1)
    return Traj(tr.x[i, idx], tr.y[i, idx], tr.yaw[i, idx], tr.v[i, idx], tr.s[i, idx], tr.present[i, idx],
                tuple(tr.size[i]), horizon_steps)


def _along_path(m, s0: float, v0: float, n: int) -> Traj:
    """Constant speed along the mover's path from ``(s0, v0)``: the others' prediction."""
    s = s0 + v0 * np.arange(n) * DT
    x, y, yaw = m.path.pose(s)
    pres = s < m.path.length - m.size[0] / 2
    return Traj(x, y, yaw, np.full(n, v0), s, pres, m.size, int(round(m.seen_horizon / DT)))


def _window(path: Path, s: float, ahead: float, behind: float = 10.0) -> tuple[Path, float]:
    """The part of ``path`` from ``s - behind`` to ``s + ahead`` (samples as they are) and its start's
    arc length: ``drive``'s corridor tests cost in proportion to the path's length."""
    j0 = max(int(np.searchsorted(path.s, s - behind)) - 1, 0)
    j1 = min(int(np.searchsorted(path.s, s + ahead)) + 1, len(path.s) - 1)
    if j1 - j0 < 2 or (j0 == 0 and j1 == len(path.s) - 1):
        return path, 0.0
    return Path(path.xy[j0:j1 + 1], resample=False), float(path.s[j0])


def is_reactive(m) -> bool:
    """Vehicles on paths react; pedestrians and static objects replay their logs."""
    return m.path is not None and not m.is_ped


def react(tracks: AgentTracks, log: AgentTracks, movers: list, t: int, ego: Traj, steps: int = 5) -> None:
    """Advance the reactive vehicles from step ``t`` to ``t + steps`` in place (``tracks``).

    Args:
        log: the logged tracks (the cap ``s <= s_log`` and the pedestrians / statics).
        movers: the agents' :class:`Mover` s, in the world's priority order.
        ego: the ego's prediction from step ``t`` (``>= REACT_HORIZON_S / DT + 1`` steps).
    """
    n = int(round(REACT_HORIZON_S / DT)) + 1
    N = tracks.x.shape[1]
    hi = min(t + steps, N - 1)
    preds: list[Traj] = []
    for j, m in enumerate(movers):
        if is_reactive(m):
            preds.append(_along_path(m, float(tracks.s[j, t]), float(tracks.v[j, t]), n))
        else:
            preds.append(_slice(log, j, t, n, int(round(m.seen_horizon / DT))))
    for i, m in enumerate(movers):
        if not is_reactive(m) or not tracks.present[i, t]:
            continue
        s_now, v_now = float(tracks.s[i, t]), float(tracks.v[i, t])
        if math.hypot(tracks.x[i, t] - ego.x[0], tracks.y[i, t] - ego.y[0]) > REACT_RANGE + (v_now + ego.v[0]) * REACT_HORIZON_S:
            continue  # cannot meet the ego within the horizon: its log stands (tracks is a copy of it)
        path, s_off = _window(m.path, s_now, max(v_now, m.v_des) * REACT_HORIZON_S + 90.0 + m.size[0])
        me = replace(m, path=path, s0=s_now - s_off, v0=v_now, hard_brake=None)
        others = [ego] + [p for j, p in enumerate(preds) if j != i]
        tr = drive(me, others, n)
        tr.s = tr.s + s_off
        preds[i] = tr
        for k in range(1, hi - t + 1):
            s_log = log.s[i, t + k]
            capped = tr.s[k] > s_log
            s = float(s_log if capped else tr.s[k])
            x, y, yaw = m.path.pose(s)
            tracks.x[i, t + k], tracks.y[i, t + k], tracks.yaw[i, t + k] = x, y, yaw
            tracks.s[i, t + k] = s
            tracks.v[i, t + k] = log.v[i, t + k] if capped else tr.v[k]
            tracks.present[i, t + k] = s < m.path.length - m.size[0] / 2
