"""The synthetic ego's three frames, on flat ground, global ``(x, y, yaw)``.

- box centre: what the traffic simulation moves (:class:`~coirl.datamodules.synth.traffic.Traj`
  of the expert), :data:`EGO_BOX_OFFSET` m ahead of
- the rear axle: the nuScenes ego-frame origin, the pose the generator writes to ``ego_pose``
  and the closed loop's ego state;
- LIDAR_TOP: :data:`~coirl.datamodules.synth.rig.LIDAR_TRANSLATION` from the rear axle, its
  axes the ego's turned by :data:`~coirl.datamodules.synth.rig.LIDAR_ROTATION` (-90 deg): x to
  the ego's right, y forward, the frame of every plan, history, command and box of a batch
  (``datamodules/schema.py``).

The generator writes its poses and lidar points with these functions and the closed loop
(:mod:`coirl.sim`) drives with them, so both place the ego and the lidar to the bit. Poses are
Python floats (``math`` trigonometry, as the generator has always computed them).
"""

from __future__ import annotations

import math

import numpy as np

from coirl.datamodules.synth.rig import LIDAR_TRANSLATION
from coirl.geometry import EGO_FORWARD_OFFSET

#: The ego box's centre ahead of the rear axle (m): the lidar's offset plus the box's.
EGO_BOX_OFFSET: float = LIDAR_TRANSLATION[0] + EGO_FORWARD_OFFSET


def rear_from_centre(cx: float, cy: float, yaw: float) -> tuple[float, float]:
    """Rear-axle position of the box-centre pose ``(cx, cy, yaw)`` (what ``ego_pose`` holds)."""
    return cx - EGO_BOX_OFFSET * math.cos(yaw), cy - EGO_BOX_OFFSET * math.sin(yaw)


def centre_from_rear(x: float, y: float, yaw: float) -> tuple[float, float]:
    """Box-centre position of the rear-axle pose ``(x, y, yaw)``."""
    return x + EGO_BOX_OFFSET * math.cos(yaw), y + EGO_BOX_OFFSET * math.sin(yaw)


def lidar_xy(x: float, y: float, yaw: float) -> np.ndarray:
    """Global position ``[2]`` of the lidar origin of the rear-axle pose ``(x, y, yaw)``."""
    c, s = math.cos(yaw), math.sin(yaw)
    tx, ty = LIDAR_TRANSLATION[0], LIDAR_TRANSLATION[1]
    return np.array([x + c * tx - s * ty, y + s * tx + c * ty])


def global_to_lidar(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Global points ``[K, 2]`` -> lidar frame ``[K, 2]`` (x right, y forward) of the rear-axle ``pose``."""
    o = lidar_xy(*pose)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = np.asarray(xy, float).reshape(-1, 2) - o
    forward, left = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return np.stack([-left, forward], axis=1)


def lidar_to_global(pts: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Lidar-frame points ``[K, 2]`` of the rear-axle ``pose`` -> global ``[K, 2]`` (inverse of
    :func:`global_to_lidar`)."""
    o = lidar_xy(*pose)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    p = np.asarray(pts, float).reshape(-1, 2)
    return np.stack([o[0] + c * p[:, 1] + s * p[:, 0], o[1] + s * p[:, 1] - c * p[:, 0]], axis=1)


def plan_to_global(plan: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Per-step displacements ``[n, 2]`` (lidar frame of ``pose``) -> global lidar positions
    ``[n + 1, 2]`` at 0, 0.5, ..., 0.5 n s (row 0: the lidar now)."""
    pos = np.concatenate([np.zeros((1, 2)), np.cumsum(np.asarray(plan, float), axis=0)])
    return lidar_to_global(pos, pose)
