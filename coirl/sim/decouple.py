"""Decoupled diagnostics (``coirl sim --decouple``): the planner's plan with its speed or its
steering replaced by the log's, before the tracker follows it.

A plan ``[n, 2]`` (per-step displacements, lidar frame of the ego now: x right, y forward, 0.5 s
apart) is two things: a path (the polyline from the lidar through its cumulative positions) and
a speed profile (the cumulative arc lengths along it at 0.5, 1, ..., 3 s). Each mode keeps one of
them from the planner and takes the other from the expert's log:

``none``
    the plan as the planner gave it.
``speed_from_log``
    the plan's path, with the points at the arc lengths that keep the ego at the expert's logged
    progress along the route over the same 0.5..3 s (:func:`log_arclengths`: the log's progress at
    ``t + 5k`` less the ego's own; at the expert's logged pose its speed profile), measured along
    the path from the ego's lidar (:func:`speed_from_log`); past the path's end it goes on along
    its last segment, a path of no length straight ahead (+y).
``lateral_from_log``
    the plan's own arc lengths, placed on the log's path ahead of the ego: the route of the
    expert's lidar from the ego box centre's projection onto the route
    (:func:`coirl.sim.command.ego_arclength`), in the ego's lidar frame (:func:`log_path`,
    :func:`lateral_from_log`). An ego off its lane is led back onto the route: the first point
    is on the route, the tracker steers to it.

Plain functions, no state; :func:`decouple` is what the loop calls.
"""

from __future__ import annotations

import math

import numpy as np

from coirl.datamodules.schema import N_FUTURE
from coirl.datamodules.synth.frames import global_to_lidar, lidar_xy, rear_from_centre
from coirl.sim.command import ego_arclength
from coirl.sim.expert import log_progress  # noqa: F401 (also this module's name)

DECOUPLE_MODES = ("none", "speed_from_log", "lateral_from_log")
MIN_SEGMENT_M = 1e-9  # a polyline segment shorter than this has no direction
ROUTE_END_EXTENSION_M = 10.0  # the log's path goes on straight this far past the route's end (then along it)


def positions(plan: np.ndarray) -> np.ndarray:
    """Per-step displacements ``[n, 2]`` -> the polyline ``[n + 1, 2]`` from the origin through
    their cumulative positions."""
    return np.concatenate([np.zeros((1, 2)), np.cumsum(np.asarray(plan, float).reshape(-1, 2), axis=0)])


def cumulative_lengths(path_pts: np.ndarray) -> np.ndarray:
    """Arc length ``[n + 1]`` of the polyline ``path_pts [n + 1, 2]`` at each of its points (0 at the first)."""
    seg = np.linalg.norm(np.diff(np.asarray(path_pts, float), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_path(path_pts: np.ndarray, arclengths: np.ndarray) -> np.ndarray:
    """The points ``[m, 2]`` at ``arclengths [m]`` (m, >= 0) along the polyline ``path_pts [n + 1, 2]``
    from its first point (linear between its points). Past its end the path goes on along its last
    segment of any length; a path of no length goes straight ahead from its first point (+y, the
    lidar frame's forward)."""
    p = np.asarray(path_pts, float).reshape(-1, 2)
    a = np.maximum(np.asarray(arclengths, float).reshape(-1), 0.0)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.flatnonzero(seg > MIN_SEGMENT_M)
    if len(keep) == 0:
        return p[0] + a[:, None] * np.array([0.0, 1.0])
    p = np.concatenate([p[:1], p[keep + 1]])  # zero-length segments dropped: arc length strictly increasing
    s = cumulative_lengths(p)
    out = np.stack([np.interp(a, s, p[:, 0]), np.interp(a, s, p[:, 1])], axis=1)
    past = a > s[-1]
    if past.any():
        u = (p[-1] - p[-2]) / (s[-1] - s[-2])
        out[past] = p[-1] + (a[past] - s[-1])[:, None] * u
    return out


def _displacements(pts: np.ndarray) -> np.ndarray:
    """Points ``[n, 2]`` after the origin -> per-step displacements ``[n, 2]`` from the origin."""
    return np.diff(np.concatenate([np.zeros((1, 2)), pts]), axis=0)


def log_arclengths(scene, pose: np.ndarray, t: int, n: int = N_FUTURE) -> np.ndarray:
    """The arc lengths ``[n]`` (m, >= 0) the log asks of the ego over 0.5..n/2 s from step ``t``:
    the expert's logged progress along the route at ``t + 5k`` (:func:`log_progress`) less the
    ego box centre's own (:func:`ego_arclength` of the rear-axle ``pose [>= 3]``), clipped at 0.
    On the expert's logged pose: the expert's own speed profile; behind it (a tracker's lag) the
    ego catches up, ahead of it it waits; a lateral offset does not enter."""
    return np.maximum(log_progress(scene, t, n) - ego_arclength(scene, pose), 0.0)


def speed_from_log(plan: np.ndarray, arclengths: np.ndarray) -> np.ndarray:
    """The plan's path at the log's speed.

    Args:
        plan: ``[n, 2]`` the planner's per-step displacements (lidar frame).
        arclengths: ``[n]`` cumulative arc lengths (m) to cover by 0.5, 1, ..., n/2 s
            (:func:`log_arclengths`).

    Returns:
        ``[n, 2]`` displacements whose cumulative positions lie on the plan's path (the polyline
        from the origin through the plan's positions, continued past its end: :func:`resample_path`)
        at ``arclengths`` from the origin.
    """
    return _displacements(resample_path(positions(plan), arclengths))


def log_path(scene, pose: np.ndarray) -> np.ndarray:
    """The log's path ahead of the ego, ``[J, 2]`` in the ego's lidar frame (x right, y forward).

    Row 0: the lidar of a car whose box centre is on the route at the ego's projection ``s0``
    (:func:`ego_arclength`), heading along it (as :func:`coirl.sim.command.route_rear_pose`);
    then the lidar positions of such a car at the route's samples past ``s0`` (the path the
    expert's lidar drives), and one point :data:`ROUTE_END_EXTENSION_M` m straight on from the
    route's end along its last heading.

    Args:
        scene: a :class:`coirl.sim.scenes.SimScene` (its ``route``: ``xy [R, 2]``, ``s [R]``, ``pose(s)``).
        pose: ``[>= 3]`` the ego's rear-axle ``x, y, yaw`` (global).
    """
    s0 = ego_arclength(scene, pose)
    route = scene.route
    ss = np.concatenate([[s0], route.s[route.s > s0 + MIN_SEGMENT_M]])
    rear = [(*rear_from_centre(float(a), float(b), float(c)), float(c)) for a, b, c in zip(*route.pose(ss))]
    x, y, yaw = rear[-1]  # the route's end (its last sample, or s0 there)
    rear.append((x + ROUTE_END_EXTENSION_M * math.cos(yaw), y + ROUTE_END_EXTENSION_M * math.sin(yaw), yaw))
    pts = np.stack([lidar_xy(*r) for r in rear])
    return global_to_lidar(pts, tuple(float(v) for v in pose[:3]))


def lateral_from_log(plan: np.ndarray, path_pts: np.ndarray) -> np.ndarray:
    """The plan's speed on the log's path.

    Args:
        plan: ``[n, 2]`` the planner's per-step displacements (lidar frame).
        path_pts: ``[J, 2]`` the log's path ahead of the ego in the same frame (:func:`log_path`),
            from the ego's projection onto it.

    Returns:
        ``[n, 2]`` displacements from the origin (the ego's lidar) to points on ``path_pts`` at the
        plan's own cumulative arc lengths, measured along ``path_pts`` from its first point.
    """
    return _displacements(resample_path(path_pts, cumulative_lengths(positions(plan))[1:]))


def decouple(mode: str, plan: np.ndarray, scene, pose: np.ndarray, t: int) -> np.ndarray:
    """The plan ``[n, 2]`` the tracker follows under ``mode`` (:data:`DECOUPLE_MODES`) at step ``t``,
    the ego at the rear-axle ``pose [>= 3]`` in ``scene``: the plan itself for ``none``."""
    if mode == "none":
        return plan
    if mode == "speed_from_log":
        return speed_from_log(plan, log_arclengths(scene, pose, t, len(plan)))
    if mode == "lateral_from_log":
        return lateral_from_log(plan, log_path(scene, pose))
    raise ValueError(f"decouple mode {mode!r} is not one of {', '.join(DECOUPLE_MODES)}")
