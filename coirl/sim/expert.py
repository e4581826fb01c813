"""The logged expert as a state and as a plan, from any ego pose.

``scene`` is anything with the expert's logged :class:`~coirl.datamodules.synth.traffic.Traj`
(``expert``) and the route it drove (``route``: ``s``, ``kappa``, ``pose(s)``): a
:class:`coirl.sim.scenes.SimScene`, or a scene being generated
(:mod:`coirl.datamodules.synth.recovery`). Used by the closed loop (:mod:`.loop`: the tracked
expert and the start offsets), the decoupled diagnostics (:mod:`.decouple`) and the world's
recovery clips; it imports nothing of the simulator but its tracker's limits, so the world's
generator can use it.
"""

from __future__ import annotations

import math

import numpy as np

from coirl.datamodules.schema import N_FUTURE
from coirl.datamodules.synth.frames import global_to_lidar, lidar_xy, rear_from_centre
from coirl.datamodules.synth.traffic import DT, STEPS_PER_KEYFRAME
from coirl.sim.tracker import Limits


def log_progress(scene, t: int, n: int = N_FUTURE) -> np.ndarray:
    """The expert's logged arc length along its route ``[n]`` at steps ``t + 5k`` (k = 1..n); past
    the log's end it goes on at its last speed (as :func:`expert_plan` does)."""
    e = scene.expert
    steps = t + STEPS_PER_KEYFRAME * np.arange(1, n + 1)
    last = e.n - 1
    return np.where(steps <= last, e.s[np.minimum(steps, last)], e.s[last] + e.v[last] * (steps - last) * DT)


def expert_rear_state(scene, t: int) -> np.ndarray:
    """``[5]`` rear-axle state of the logged expert at step ``t`` (wheel angle from the route's curvature)."""
    e = scene.expert
    x, y = rear_from_centre(float(e.x[t]), float(e.y[t]), float(e.yaw[t]))
    kappa = float(np.interp(e.s[t], scene.route.s, scene.route.kappa))
    return np.array([x, y, float(e.yaw[t]), float(e.v[t]), math.atan(Limits().wheelbase * kappa)])


def expert_plan(scene, pose: np.ndarray, t: int, n: int = N_FUTURE) -> np.ndarray:
    """The expert's logged lidar positions at ``t + 5k`` (k = 1..n) as per-step displacements
    ``[n, 2]`` from the lidar at ``pose``; past the log's end the expert goes on along its route
    at its last speed."""
    cx, cy, yaw = scene.route.pose(log_progress(scene, t, n))
    pts = np.stack([lidar_xy(*rear_from_centre(a, b, c), c) for a, b, c in zip(cx, cy, yaw)])
    loc = np.concatenate([np.zeros((1, 2)), global_to_lidar(pts, tuple(pose[:3]))])
    return np.diff(loc, axis=0)


def offset_pose(pose: np.ndarray, lateral: float, dyaw: float) -> np.ndarray:
    """A copy of the rear-axle state ``pose [5]`` moved ``lateral`` m to its left (right when
    negative) and turned by ``dyaw`` rad (counter-clockwise); speed and wheel angle kept."""
    out = np.array(pose, float)
    out[0] -= lateral * math.sin(pose[2])
    out[1] += lateral * math.cos(pose[2])
    out[2] = math.remainder(pose[2] + dyaw, 2 * math.pi)
    return out
