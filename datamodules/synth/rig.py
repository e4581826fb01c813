"""The synthetic world's sensor rig: six nuScenes-like cameras, LIDAR_TOP, and their calibration.

The generator writes this rig into ``calibrated_sensor`` (:func:`camera_rig`,
:data:`LIDAR_TRANSLATION`, :data:`LIDAR_ROTATION`), the renderer (:mod:`.cameras`) draws
through it, and whoever needs the rig's lidar -> pixel matrices without reading a world (the
exporter's example inputs, the closed loop's check of a world's tables) takes them from
:func:`rig_calibration` (:meth:`Calibration.lidar2img`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion

from coirl.datamodules.prepare import make_transform
from coirl.datamodules.schema import CAMERAS

# nuScenes-like mounting (translation in the ego frame, yaw of the optical axis) and
# intrinsics at 1600 x 900 (fx, cx, cy).
CAMERA_MOUNTS: dict[str, tuple[tuple[float, float, float], float, tuple[float, float, float]]] = {
    "CAM_FRONT": ((1.70, 0.016, 1.51), 0.0, (1266.4, 816.3, 491.5)),
    "CAM_FRONT_RIGHT": ((1.55, -0.493, 1.50), math.radians(-55.0), (1260.8, 807.9, 495.3)),
    "CAM_FRONT_LEFT": ((1.52, 0.495, 1.51), math.radians(55.0), (1272.6, 826.6, 479.8)),
    "CAM_BACK": ((0.028, 0.0035, 1.58), math.pi, (809.2, 829.2, 481.8)),
    "CAM_BACK_LEFT": ((1.036, 0.485, 1.59), math.radians(110.0), (1256.7, 817.8, 451.9)),
    "CAM_BACK_RIGHT": ((1.015, -0.480, 1.56), math.radians(-110.0), (1259.5, 807.3, 501.2)),
}
# LIDAR_TOP: x right, y forward, z up in its own frame; sensor -> ego is a -90 deg yaw.
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_ROTATION = Quaternion(axis=[0, 0, 1], angle=-math.pi / 2)


@dataclass
class Camera:
    """One camera: sensor->ego rotation [3, 3], translation [3], intrinsic K [3, 3], image size."""

    channel: str
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    width: int
    height: int

    @property
    def rotation_wxyz(self) -> list[float]:
        return list(Quaternion(matrix=self.R).elements)


def camera_rig(image_size: tuple[int, int]) -> dict[str, Camera]:
    """The 6 cameras for images of ``image_size = (width, height)``; intrinsics scaled from 1600 x 900."""
    W, H = image_size
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam (x r, y d, z f) -> ego
    rig = {}
    for ch, (t, yaw, (f, cx, cy)) in CAMERA_MOUNTS.items():
        Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        sx, sy = W / 1600.0, H / 900.0
        K = np.array([[f * sx, 0, cx * sx], [0, f * sx, cy * sy], [0, 0, 1.0]])
        R = Quaternion(matrix=Rz @ base).rotation_matrix
        rig[ch] = Camera(ch, R, np.array(t, float), K, W, H)
    return rig


@dataclass
class Calibration:
    """A camera setup: the rig's (:func:`rig_calibration`) or one read from a world's tables
    (``coirl.sim.scenes.read_calibration``).

    ``cam2ego [V, 4, 4]``, ``K [V, 3, 3]`` and ``size [V, 2]`` (W, H of the camera files) in
    :data:`CAMERAS` order; ``lidar2ego [4, 4]``.
    """

    cam2ego: np.ndarray
    K: np.ndarray
    size: np.ndarray
    lidar2ego: np.ndarray

    def differences(self, other: "Calibration", tol: float = 1e-6) -> list[str]:
        """Human-readable differences from ``other`` (empty: the same camera setup)."""
        out = []
        for v, ch in enumerate(CAMERAS):
            if tuple(self.size[v]) != tuple(other.size[v]):
                out.append(f"{ch} is {self.size[v][0]}x{self.size[v][1]} here, {other.size[v][0]}x{other.size[v][1]} there")
            elif np.abs(self.K[v] - other.K[v]).max() > tol * max(1.0, np.abs(other.K[v]).max()):
                out.append(f"{ch} intrinsics differ")
            elif np.abs(self.cam2ego[v] - other.cam2ego[v]).max() > tol:
                out.append(f"{ch} mounting differs")
        if np.abs(self.lidar2ego - other.lidar2ego).max() > tol:
            out.append("LIDAR_TOP mounting differs")
        return out

    def lidar2img(self) -> np.ndarray:
        """``[V, 4, 4]`` float64 lidar -> pixel of the camera files, ``K @ cam<-ego @ ego<-lidar`` per view
        (the synthetic ego is flat and every sensor of a keyframe shares its pose)."""
        out = []
        for v in range(len(self.K)):
            K = np.eye(4)
            K[:3, :3] = self.K[v]
            out.append(K @ np.linalg.inv(self.cam2ego[v]) @ self.lidar2ego)
        return np.stack(out)


def rig_calibration(image_size: tuple[int, int]) -> Calibration:
    """The rig's calibration for camera files of ``image_size = (W, H)``, as the generator writes it into
    ``calibrated_sensor`` and a reader (:func:`coirl.datamodules.prepare.make_transform`) reads it back."""
    rig = camera_rig(tuple(image_size))
    return Calibration(np.stack([make_transform(rig[ch].t, rig[ch].rotation_wxyz) for ch in CAMERAS]),
                       np.stack([rig[ch].K for ch in CAMERAS]),
                       np.asarray([(rig[ch].width, rig[ch].height) for ch in CAMERAS], np.int64),
                       make_transform(LIDAR_TRANSLATION, list(LIDAR_ROTATION.elements)))
