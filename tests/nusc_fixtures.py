"""Hand-built tiny nuScenes dataroots for the data tests (through the synth writer).

:func:`build_fixture` writes a dataroot from scene specs with CHOSEN ego poses
and agent tracks, so tests can check the prepare rules against numbers worked
out by hand.

Rig: LIDAR_TOP at ego (0, 0, 1.8) rotated -90 deg about z (lidar x = ego -y =
right, lidar y = ego x = forward, as in nuScenes).  CAM_FRONT at ego
(1.5, 0, 1.5) looking along ego +x (cam x right, y down, z forward); the other
cameras are CAM_FRONT turned about ego z.  Intrinsic: f = ``image_wh[0] *
0.625``, principal point at the image centre.  Images are solid colours:
camera v has RGB ``CAM_COLOURS[v]``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from coirl.datamodules.schema import CAMERAS
from coirl.datamodules.synth.writer import MapBuilder, NuScenesWriter, write_map_expansion

LIDAR_XYZ = (0.0, 0.0, 1.8)
LIDAR_ROT = (np.cos(-np.pi / 4), 0.0, 0.0, np.sin(-np.pi / 4))
FRONT_XYZ = (1.5, 0.0, 1.5)
CAM_YAW = {"CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -55.0, "CAM_FRONT_LEFT": 55.0, "CAM_BACK": 180.0,
           "CAM_BACK_LEFT": 110.0, "CAM_BACK_RIGHT": -110.0}
CAM_COLOURS = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 30), (30, 200, 200), (200, 30, 200)]
T0 = 1_500_000_000_000_000
DT = 500_000


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation by ``yaw`` radians about +z."""
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def _mat_to_quat(r: np.ndarray) -> tuple[float, float, float, float]:
    w = np.sqrt(max(1.0 + r[0, 0] + r[1, 1] + r[2, 2], 1e-12)) / 2
    return (float(w), float((r[2, 1] - r[1, 2]) / (4 * w)), float((r[0, 2] - r[2, 0]) / (4 * w)),
            float((r[1, 0] - r[0, 1]) / (4 * w)))


def camera_rotation(channel: str) -> tuple[float, float, float, float]:
    """cam -> ego quaternion of a fixture camera."""
    front = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    a = np.deg2rad(CAM_YAW[channel])
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return _mat_to_quat(rz @ front)


def intrinsic(image_wh: tuple[int, int]) -> np.ndarray:
    w, h = image_wh
    f = 0.625 * w
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def build_fixture(root: str | Path, scenes: list[dict], *, version: str = "v1.0-fixture",
                  image_wh: tuple[int, int] = (160, 90), write_images: bool = True, write_map: bool = True,
                  road_half_width: float = 5.0, splits: dict[str, list[str]] | None = None,
                  cam_pose_forward: float = 0.0) -> Path:
    """Write a dataroot; returns ``root``.

    Args:
        scenes: dicts with ``name``, ``location`` (default singapore-onenorth),
            ``poses`` [(x, y, yaw)] global ego poses, one per keyframe, and
            optional ``agents``: dicts with ``category``, ``boxes`` {keyframe
            index: (x, y, yaw)} (global; a gap ends the annotation chain's
            contiguity), ``size_wlh``, ``num_lidar_pts``, ``num_radar_pts``.
        road_half_width: drivable area = global band |y| <= this, |x| <= 2000.
        cam_pose_forward: camera sample_data use an ego pose this far ahead
            (along the ego heading) of the lidar's, to test the ego(t_cam) hop.
    """
    root = Path(root)
    w = NuScenesWriter(root, version)
    w.add_default_sensors()
    lidar_cs = w.add_calibrated_sensor("LIDAR_TOP", LIDAR_XYZ, LIDAR_ROT)
    k = intrinsic(image_wh)
    cam_cs = {}
    for ch in CAMERAS:
        a = np.deg2rad(CAM_YAW[ch])
        xyz = (FRONT_XYZ[0] * np.cos(a), FRONT_XYZ[0] * np.sin(a), FRONT_XYZ[2])
        cam_cs[ch] = w.add_calibrated_sensor(ch, xyz, camera_rotation(ch), camera_intrinsic=k)
    images = {}
    if write_images:
        for v, ch in enumerate(CAMERAS):
            img = np.zeros((image_wh[1], image_wh[0], 3), np.uint8)
            img[:] = CAM_COLOURS[v][::-1]  # BGR on disk
            ok, buf = cv2.imencode(".png", img)
            images[ch] = buf.tobytes()
    locations = set()
    for si, spec in enumerate(scenes):
        loc = spec.get("location", "singapore-onenorth")
        locations.add(loc)
        log = w.add_log(loc, logfile=f"log-{si}")
        sc = w.add_scene(spec["name"], log)
        samples = []
        for i, (x, y, yaw) in enumerate(spec["poses"]):
            ts = T0 + si * 100_000_000 + i * DT
            s = w.add_sample(sc, ts)
            samples.append(s)
            ep = w.add_ego_pose((x, y, 0.0), yaw_quat(yaw), ts)
            w.add_sample_data(s, ep, lidar_cs, f"samples/LIDAR_TOP/{spec['name']}_{i}.pcd.bin", "pcd", 0, 0, ts)
            ep_cam = ep
            if cam_pose_forward:
                ep_cam = w.add_ego_pose((x + cam_pose_forward * np.cos(yaw), y + cam_pose_forward * np.sin(yaw),
                                         0.0), yaw_quat(yaw), ts + 10)
            for ch in CAMERAS:
                fn = f"samples/{ch}/{spec['name']}_{i}.jpg"
                w.add_sample_data(s, ep_cam, cam_cs[ch], fn, "jpg", image_wh[0], image_wh[1], ts + 10)
                if write_images:
                    p = root / fn
                    p.parent.mkdir(parents=True, exist_ok=True)
                    p.write_bytes(images[ch])
        for ag in spec.get("agents", []):
            inst = w.add_instance(ag.get("category", "vehicle.car"))
            for i in sorted(ag["boxes"]):
                x, y, yaw = ag["boxes"][i]
                w.add_annotation(samples[i], inst, (x, y, 0.8), ag.get("size_wlh", (2.0, 4.5, 1.6)),
                                 yaw_quat(yaw), num_lidar_pts=ag.get("num_lidar_pts", 10),
                                 num_radar_pts=ag.get("num_radar_pts", 0))
    if splits is None:
        names = [s["name"] for s in scenes]
        splits = {"train": names, "val": names}
    w.write(splits=splits)
    if write_map:
        for loc in sorted(locations):
            mb = MapBuilder(loc)
            r = road_half_width
            poly = mb.add_polygon([(-2000, -r), (2000, -r), (2000, r), (-2000, r)])
            mb.add_record("drivable_area", polygon_tokens=[poly])
            write_map_expansion(root, loc, mb.layers)
    return root


def straight_scene(name: str, n: int, step: float = 5.0, location: str = "singapore-onenorth",
                   agents: list | None = None) -> dict:
    """A scene driving along global +x at ``step`` metres per keyframe from the origin."""
    return {"name": name, "location": location, "poses": [(i * step, 0.0, 0.0) for i in range(n)],
            "agents": agents or []}
