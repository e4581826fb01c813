"""The driving command in closed loop: three rules, one of which drives (``coirl sim --command``).

The dataset's command (``datamodules/prepare.py``, REFERENCE.md section 3) is the lateral x of
the ego's lidar position 3 s later (``N_FUTURE`` keyframes, clamped at the scene end) in the
lidar frame of now: ``>= 2 m`` right, ``<= -2 m`` left, else straight (x rounded to 1 um). In
closed loop the ego is off its log, so "3 s later" has to be re-defined. Every rule picks a
point of the scene's route (the path the expert's box centre drives, :class:`SimScene.route`)
and reads the command from its x through :func:`command_from_target`, the cache's own rule:

``route_frame`` (the default)
    The route's own geometry ahead of the ego's progress along it. ``s``: the ego box centre's
    projection onto the route (:func:`path_arclength`); ``tau``: the time at which the expert's
    log passes ``s`` (:func:`expert_time_at`: the step ``t`` itself while the log stands within
    :data:`S_TOL` of ``s``, so a stop in the log keeps its time); the lookahead
    ``a = s_exp(min(tau + 30, t_last)) - s_exp(tau)``, the arc length the expert's log covers in
    the 3 s after it was where the ego is (clamped at the scene's last keyframe, as the cache);
    the target is the route's lidar position at ``s + a`` in the lidar frame of a car standing
    on the route at ``s`` with the route's heading there (:func:`route_frame_target`). The ego's
    lateral drift and heading error do not enter: only where it is along the route.
``ego_frame`` (the rule before issue 30)
    The route point the expert's log reaches 3 s after step ``t``,
    ``s + s_exp(min(t + 30, t_last)) - s_exp(t)``, taken into the ego's own lidar frame
    (:func:`route_target`): a lateral offset of about 1 m or a few degrees of heading cross the
    +-2 m rule, and when the expert stands the lookahead is 0 and the offset alone decides.
``log``
    The dataset's command of the keyframe (the ego-frame rule at the expert's logged pose): the
    oracle command, whatever the ego does.

At a logged pose (the ego on the expert's log) all three are the cache's command
(``tests/test_sim.py`` checks it on every keyframe of the tiny world).
"""

from __future__ import annotations

import numpy as np

from coirl.datamodules.prepare import ego_offsets
from coirl.datamodules.schema import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT, N_FUTURE
from coirl.datamodules.synth.frames import centre_from_rear, global_to_lidar, lidar_xy, rear_from_centre
from coirl.datamodules.synth.generate import STEPS_PER_KEYFRAME
from coirl.sim.expert import offset_pose  # noqa: F401 (where the loop and the diagnostics import it)

COMMAND_RULES = ("route_frame", "ego_frame", "log")
COMMAND_NAMES = {CMD_RIGHT: "right", CMD_LEFT: "left", CMD_STRAIGHT: "straight"}
S_TOL = 1e-6  # m: the expert's log "is at" arc length s within this (a logged pose projects to 1e-12 m)
AHEAD_STEPS = N_FUTURE * STEPS_PER_KEYFRAME  # 10 Hz steps in the command's 3 s


def path_arclength(path_xy: np.ndarray, path_s: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Arc length ``[K]`` of the nearest point of the polyline ``path_xy [J, 2]`` (arc lengths
    ``path_s [J]``) to each point of ``xy [K, 2]`` (continuous: the foot on the nearest segment)."""
    a, ab = path_xy[:-1], np.diff(path_xy, axis=0)
    L2 = np.maximum((ab ** 2).sum(1), 1e-12)
    out = []
    for p in np.asarray(xy, float).reshape(-1, 2):
        u = np.clip(((p - a) * ab).sum(1) / L2, 0.0, 1.0)
        d2 = ((a + u[:, None] * ab - p) ** 2).sum(1)
        j = int(np.argmin(d2))
        out.append(path_s[j] + u[j] * (path_s[j + 1] - path_s[j]))
    return np.asarray(out)


def last_step(scene) -> int:
    """The 10 Hz step of the scene's last keyframe (where the cache clamps the future)."""
    return (scene.keyframes - 1) * STEPS_PER_KEYFRAME


def ego_arclength(scene, pose: np.ndarray) -> float:
    """Arc length along the route of the ego box centre of the rear-axle ``pose [>= 3]``."""
    cx, cy = centre_from_rear(*(float(v) for v in pose[:3]))
    return float(path_arclength(scene.route.xy, scene.route.s, np.array([[cx, cy]]))[0])


def _s_at(s_log: np.ndarray, tau: float) -> float:
    """The log's arc length at (fractional) step ``tau`` (linear between steps)."""
    return float(np.interp(tau, np.arange(len(s_log)), s_log))


def expert_time_at(s_log: np.ndarray, s: float, t: int, tol: float = S_TOL) -> float:
    """The (fractional) step at which the expert's arc length ``s_log [T]`` (non-decreasing, steps
    ``0..T-1``) is ``s``: of the interval of steps where it is within ``tol`` of ``s`` (one
    instant while the expert moves, the whole stop while it stands), the one nearest ``t``.
    Before the log's start 0, past its end ``T - 1``."""
    n = len(s_log)
    ge = np.flatnonzero(s_log >= s - tol)  # first step at or past s
    if len(ge) == 0:
        return float(n - 1)
    j = int(ge[0])
    lo = 0.0 if j == 0 else j - 1 + (s - tol - s_log[j - 1]) / max(s_log[j] - s_log[j - 1], 1e-12)
    le = np.flatnonzero(s_log <= s + tol)  # last step not past s
    if len(le) == 0:
        return 0.0
    j = int(le[-1])
    hi = float(n - 1) if j == n - 1 else j + (s + tol - s_log[j]) / max(s_log[j + 1] - s_log[j], 1e-12)
    lo, hi = min(max(lo, 0.0), n - 1.0), min(max(hi, 0.0), n - 1.0)
    return float(min(max(float(t), lo), max(lo, hi)))


def route_frame_lookahead(scene, s: float, t: int) -> float:
    """The route-frame rule's lookahead (m): the arc length the expert's log covers in the 3 s
    after it passed ``s`` (module docstring), its time clamped at the scene's last keyframe."""
    t_last = last_step(scene)
    s_log = np.asarray(scene.expert.s[:t_last + 1], float)
    tau = expert_time_at(s_log, s, t)
    return _s_at(s_log, min(tau + AHEAD_STEPS, t_last)) - _s_at(s_log, tau)


def route_rear_pose(scene, s: float) -> tuple[float, float, float]:
    """Rear-axle pose ``(x, y, yaw)`` of a car whose box centre is on the route at ``s``, heading
    along it (the expert's pose wherever its log is at ``s``)."""
    x, y, yaw = (float(v) for v in scene.route.pose(s))
    return (*rear_from_centre(x, y, yaw), yaw)


def route_frame_target(scene, pose: np.ndarray, t: int) -> np.ndarray:
    """The route-frame rule's point ``[2]`` (x right, y forward, m) at step ``t`` for the ego at
    the rear-axle ``pose``: the route's lidar position at ``s + lookahead`` in the lidar frame of
    the route's pose at ``s`` (module docstring)."""
    s = ego_arclength(scene, pose)
    here = route_rear_pose(scene, s)
    there = route_rear_pose(scene, s + route_frame_lookahead(scene, s, t))
    return global_to_lidar(lidar_xy(*there)[None], here)[0]


def route_target(scene, pose: np.ndarray, t: int) -> np.ndarray:
    """The ego-frame rule's point ``[2]`` at step ``t``: the route point the expert's log reaches
    3 s after ``t``, measured along the route from the ego's projection, in the ego's lidar frame."""
    e = scene.expert
    ahead = float(e.s[min(t + AHEAD_STEPS, last_step(scene))] - e.s[t])
    there = route_rear_pose(scene, ego_arclength(scene, pose) + ahead)
    return global_to_lidar(lidar_xy(*there)[None], tuple(float(v) for v in pose[:3]))[0]


def command_from_target(target: np.ndarray) -> int:
    """The dataset's command of a lidar-frame point ``[2]`` 3 s ahead (``prepare.ego_offsets``)."""
    return int(ego_offsets(np.stack([np.zeros(2), np.asarray(target, float)]), 0)["cmd"])


def commands(scene, pose: np.ndarray, log_pose: np.ndarray, t: int) -> dict[str, int]:
    """The command of every rule of :data:`COMMAND_RULES` at step ``t``: the ego at the rear-axle
    ``pose``, the expert's logged rear-axle pose ``log_pose`` (for ``log``)."""
    return {"route_frame": command_from_target(route_frame_target(scene, pose, t)),
            "ego_frame": command_from_target(route_target(scene, pose, t)),
            "log": command_from_target(route_target(scene, log_pose, t))}


def command_flips(ticks: list[dict[str, int]]) -> dict:
    """How often each rule's command differs from the log's at the same keyframe.

    Args:
        ticks: per tick the commands of every rule (:func:`commands`).

    Returns:
        ``{"ticks": n, "flips": {rule: count}, "counts": {rule: {"right", "left", "straight"}}}``
        (``flips`` for the rules other than ``log``).
    """
    flips = {r: sum(c[r] != c["log"] for c in ticks) for r in COMMAND_RULES if r != "log"}
    counts = {r: {name: sum(c[r] == k for c in ticks) for k, name in COMMAND_NAMES.items()} for r in COMMAND_RULES}
    return {"ticks": len(ticks), "flips": flips, "counts": counts}
