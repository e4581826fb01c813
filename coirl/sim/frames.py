"""Poses of the ego and the lidar frame of the batch.

The closed loop's ego pose is the nuScenes ego-frame origin (the rear axle, on the ground):
``(x, y, yaw)`` global. The synthetic world's expert is simulated as its box centre,
:data:`EGO_BOX_OFFSET` m ahead; the LIDAR_TOP origin is :data:`LIDAR_TRANSLATION` from the
ego-frame origin, its axes x right, y forward (a -90 deg yaw, ``LIDAR_ROTATION``): the frame
of every plan, history and command (``datamodules/schema.py``).
"""

from __future__ import annotations

import math

import numpy as np

from coirl.datamodules.synth.cameras import EGO_BOX_OFFSET
from coirl.datamodules.synth.rig import LIDAR_ROTATION, LIDAR_TRANSLATION

LIDAR_YAW = float(LIDAR_ROTATION.yaw_pitch_roll[0])  # -pi/2: lidar x axis = ego's right


def centre_from_rear(x: float, y: float, yaw: float) -> tuple[float, float]:
    """Ego box centre of the rear-axle pose."""
    return x + EGO_BOX_OFFSET * math.cos(yaw), y + EGO_BOX_OFFSET * math.sin(yaw)


def rear_from_centre(cx, cy, yaw):
    """Rear-axle position(s) of box-centre position(s) (as ``generate_scene`` writes ego poses)."""
    return cx - EGO_BOX_OFFSET * np.cos(yaw), cy - EGO_BOX_OFFSET * np.sin(yaw)


def lidar_xy(x: float, y: float, yaw: float) -> np.ndarray:
    """Global position ``[2]`` of the lidar origin for a rear-axle pose."""
    c, s = math.cos(yaw), math.sin(yaw)
    tx, ty = LIDAR_TRANSLATION[0], LIDAR_TRANSLATION[1]
    return np.array([x + c * tx - s * ty, y + s * tx + c * ty])


def global_to_lidar(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Global points ``[K, 2]`` -> lidar frame ``[K, 2]`` of the rear-axle ``pose``."""
    o = lidar_xy(*pose)
    a = pose[2] + LIDAR_YAW
    c, s = math.cos(a), math.sin(a)
    d = np.asarray(xy, float).reshape(-1, 2) - o
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def lidar_to_global(pts: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Lidar-frame points ``[K, 2]`` of the rear-axle ``pose`` -> global ``[K, 2]``."""
    o = lidar_xy(*pose)
    a = pose[2] + LIDAR_YAW
    c, s = math.cos(a), math.sin(a)
    p = np.asarray(pts, float).reshape(-1, 2)
    return np.stack([o[0] + c * p[:, 0] - s * p[:, 1], o[1] + s * p[:, 0] + c * p[:, 1]], axis=1)


def plan_to_global(plan: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Per-step displacements ``[n, 2]`` (lidar frame) -> global lidar positions ``[n + 1, 2]``
    at 0, 0.5, ..., 0.5 n s (row 0: the lidar now)."""
    pos = np.concatenate([np.zeros((1, 2)), np.cumsum(np.asarray(plan, float), axis=0)])
    return lidar_to_global(pos, pose)


def wrap(a):
    """Angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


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
