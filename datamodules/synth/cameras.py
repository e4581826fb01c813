"""The numpy renderer of the camera rig (:mod:`.rig`).

Rendering of one camera image:
  1. ground: every pixel ray below the horizon meets z = 0 at a point whose
     ego-frame position is fixed for the rig (flat world, flat ego), so per
     frame only a 2D rigid transform and a lookup in the scene's BEV colour
     raster (:class:`BevRaster`) are needed; far ground fades into haze;
  2. sky: a vertical gradient above the horizon;
  3. agents: shaded cuboids, faces clipped at the near plane and filled with
     ``cv2.fillConvexPoly`` in painter's order (farthest first).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from coirl.datamodules.synth.rig import Camera, camera_rig
from coirl.datamodules.synth.world import World, _polys


CLASS_COLOURS: dict[str, tuple[int, int, int]] = {  # BGR
    "vehicle.car": (50, 50, 210),
    "vehicle.truck": (40, 150, 235),
    "vehicle.bus.rigid": (200, 150, 40),
    "vehicle.bicycle": (200, 60, 200),
    "human.pedestrian.adult": (60, 200, 60),
    "human.pedestrian.child": (120, 230, 90),
    "movable_object.barrier": (30, 200, 240),
    "movable_object.trafficcone": (0, 110, 255),
}
FACE_SHADE = (0.95, 0.7, 0.55, 0.8, 1.15, 0.4)  # +x, -x, +y, -y, top, bottom


class BevRaster:
    """The scene's ground colours, BGR uint8 [rows, cols, 3] at ``res`` m per cell."""

    def __init__(self, world: World, rng: np.random.Generator, res: float = 0.2, margin: float = 60.0):
        st = world.style
        x0, y0, x1, y1 = world.drivable.bounds
        self.x0, self.y1 = x0 - margin, y1 + margin
        self.res = res
        cols = int((x1 - x0 + 2 * margin) / res) + 1
        rows = int((y1 - y0 + 2 * margin) / res) + 1
        img = np.empty((rows, cols, 3), np.uint8)
        img[:] = st.offroad
        self.img = img
        self._fill(world.drivable.buffer(st.walk_width, join_style=2), st.sidewalk)
        self._fill(world.drivable, st.asphalt)
        for p in world.parking_polys:
            self._fill(p, tuple(int(c * 0.9) for c in st.asphalt))
        for xy in world.edge_lines:
            self._line(xy, st.marking, 0.15)
        for xy in world.lane_dividers:
            self._line(xy, st.marking, 0.15, dash=(3.0, 6.0))
        for xy in world.road_dividers:  # the look of the road's class (world.centre_style)
            if world.centre == "double":
                nrm = _normals(xy)
                self._line(xy + 0.18 * nrm, st.centre_line, 0.12)
                self._line(xy - 0.18 * nrm, st.centre_line, 0.12)
            elif world.centre == "dashed":
                self._line(xy, st.centre_line, 0.15, dash=(3.0, 3.0))
            else:
                self._line(xy, st.centre_line, 0.15)
        for p in world.stop_lines:
            self._fill(p, st.marking)
        for arm, p in zip(world.arms.values(), world.crossings):
            self._zebra(arm, world, st.crossing)
        self.img = np.clip(self.img.astype(np.int16) + ground_texture(rng, rows, cols, res), 0, 255).astype(np.uint8)

    def to_px(self, xy) -> np.ndarray:
        xy = np.asarray(xy, float)
        return np.stack([(xy[..., 0] - self.x0) / self.res, (self.y1 - xy[..., 1]) / self.res], axis=-1)

    def _fill(self, geom, colour) -> None:
        for poly in _polys(geom, 0.0):
            ext = np.round(self.to_px(np.asarray(poly.exterior.coords)) * 4).astype(np.int32)
            cv2.fillPoly(self.img, [ext], colour, lineType=cv2.LINE_8, shift=2)

    def _line(self, xy, colour, width: float, dash: tuple[float, float] | None = None) -> None:
        xy = np.asarray(xy, float)
        if len(xy) < 2:
            return
        thick = max(int(round(width / self.res)), 1)
        if dash is None:
            segs = [xy]
        else:
            s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
            on = (s % (dash[0] + dash[1])) < dash[0]
            segs, cur = [], []
            for p, o in zip(xy, on):
                if o:
                    cur.append(p)
                elif cur:
                    segs.append(np.asarray(cur))
                    cur = []
            if cur:
                segs.append(np.asarray(cur))
        pts = [np.round(self.to_px(sg) * 4).astype(np.int32) for sg in segs if len(sg) >= 2]
        cv2.polylines(self.img, pts, False, colour, thick, lineType=cv2.LINE_8, shift=2)

    def _zebra(self, arm, world: World, colour) -> None:
        W = world.width
        for off in np.arange(-W / 2 + 0.4, W / 2 - 0.2, 1.0):
            x, y, yaw = arm.centre.pose(np.array([1.0, 4.0]))
            n = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
            p0 = np.stack([x, y], 1) + n * off
            p1 = p0 + n * 0.5
            quad = np.stack([p0[0], p0[1], p1[1], p1[0]])
            cv2.fillConvexPoly(self.img, np.round(self.to_px(quad) * 4).astype(np.int32), colour, shift=2)

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Colours [..., 3] at global points ``xy`` [..., 2] (off-raster: last row/col clamp)."""
        c = ((xy[..., 0] - self.x0) / self.res).astype(np.int64)
        r = ((self.y1 - xy[..., 1]) / self.res).astype(np.int64)
        np.clip(c, 0, self.img.shape[1] - 1, out=c)
        np.clip(r, 0, self.img.shape[0] - 1, out=r)
        return self.img[r, c]


TEXTURE_FINE_STD = 5.0  # grey levels, per raster cell (grain)
TEXTURE_COARSE_STD = 14.0  # grey levels, smooth blobs of ~TEXTURE_COARSE_M (wear, patches, stains)
TEXTURE_COARSE_M = 1.2


def ground_texture(rng: np.random.Generator, rows: int, cols: int, res: float) -> np.ndarray:
    """World-fixed brightness texture ``[rows, cols, 1]`` int16 added to every ground cell.

    Fine grain (one value per ``res`` cell) plus smooth blobs about ``TEXTURE_COARSE_M`` wide
    (a coarse normal field, bilinearly upsampled). Worn asphalt, patches and stains are what
    makes the ground's motion between two frames visible in real cameras: with the grain alone
    (world v2), a 0.2 m pattern averaged away at demo resolution, the flat-ground matching of
    frames T-1 and T (``model.motion``) locked onto agents moving with the ego (world v3).
    """
    step = max(int(round(TEXTURE_COARSE_M / res)), 1)
    coarse = rng.normal(0.0, TEXTURE_COARSE_STD, size=(rows // step + 2, cols // step + 2)).astype(np.float32)
    coarse = cv2.resize(coarse, ((cols // step + 2) * step, (rows // step + 2) * step),
                        interpolation=cv2.INTER_LINEAR)[:rows, :cols]
    fine = rng.normal(0.0, TEXTURE_FINE_STD, size=(rows, cols)).astype(np.float32)
    return np.round(coarse + fine).astype(np.int16)[..., None]


def _normals(xy: np.ndarray) -> np.ndarray:
    g = np.gradient(xy, axis=0)
    g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
    return np.stack([-g[:, 1], g[:, 0]], axis=1)


class Renderer:
    """Precomputed per-camera rays for a rig; :meth:`render` draws one frame."""

    MAX_T = 250.0

    def __init__(self, rig: dict[str, Camera], sky_top, sky_horizon, haze):
        self.rig = rig
        self.cache = {}
        for ch, cam in rig.items():
            u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
            rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T
            d = rays @ cam.R.T  # ego frame
            dz = d[..., 2]
            ground = dz < -1e-4
            t = np.where(ground, -cam.t[2] / np.where(ground, dz, -1.0), np.inf)
            ground &= t < self.MAX_T
            hit = cam.t[None, None, :2] + d[..., :2] * t[..., None]
            elev = np.arctan2(dz, np.linalg.norm(d[..., :2], axis=-1))
            a = np.clip(elev / 0.5, 0, 1)[..., None]
            sky = (np.asarray(sky_horizon, float) * (1 - a) + np.asarray(sky_top, float) * a)
            haze_w = np.clip((t - 40.0) / (self.MAX_T - 40.0), 0, 1)[..., None] * 0.8
            self.cache[ch] = (ground, hit[ground], sky.astype(np.uint8), haze_w[ground], np.asarray(haze, float))

    def render(self, raster: BevRaster, ego_xy, ego_yaw: float, boxes: list[dict]) -> dict[str, np.ndarray]:
        """Images [H, W, 3] BGR per channel.

        Args:
            ego_xy, ego_yaw: global pose of the ego frame origin.
            boxes: dicts with ``x, y, yaw, length, width, height, colour`` (global, z from 0).
        """
        c, s = math.cos(ego_yaw), math.sin(ego_yaw)
        Rg = np.array([[c, -s], [s, c]])
        out = {}
        corners = np.stack([cuboid_corners(b) for b in boxes]) if boxes else None  # [B, 8, 3], once per frame
        for ch, cam in self.rig.items():
            ground, hit, sky, haze_w, haze = self.cache[ch]
            img = sky.copy()
            g = hit @ Rg.T + np.asarray(ego_xy, float)
            col = raster.lookup(g).astype(np.float32)
            img[ground] = (col * (1 - haze_w) + haze * haze_w).astype(np.uint8)
            self._draw_boxes(img, cam, ego_xy, ego_yaw, boxes, corners)
            out[ch] = img
        return out

    @staticmethod
    def _draw_boxes(img, cam: Camera, ego_xy, ego_yaw: float, boxes: list[dict], corners: np.ndarray | None) -> None:
        """Shaded cuboids, farthest first; only camera-facing faces are filled.
        ``corners [B, 8, 3]``: the boxes' :func:`cuboid_corners`, computed once per frame."""
        if not boxes:
            return
        c, s = math.cos(ego_yaw), math.sin(ego_yaw)
        cam_g = np.array([ego_xy[0] + c * cam.t[0] - s * cam.t[1], ego_xy[1] + s * cam.t[0] + c * cam.t[1],
                          cam.t[2]])
        Rge = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        pe = (corners - np.array([ego_xy[0], ego_xy[1], 0.0])) @ Rge.T
        pc = (pe - cam.t) @ cam.R  # [B, 8, 3] camera frame
        zmax = pc[..., 2].max(1)
        zsafe = np.maximum(pc[..., 2], 0.2)
        uv = pc[..., :2] * (cam.K[0, 0] / zsafe)[..., None] + cam.K[:2, 2]
        all_front = (pc[..., 2] > 0.2).all(1)
        outside = all_front & ((uv[..., 0].max(1) < 0) | (uv[..., 0].min(1) > cam.width)
                               | (uv[..., 1].max(1) < 0) | (uv[..., 1].min(1) > cam.height))
        keep = np.nonzero((zmax > 0.2) & ~outside)[0]
        if len(keep) == 0:
            return
        dist = np.linalg.norm(corners[keep].mean(1)[:, :2] - cam_g[:2], axis=1)
        for i in keep[np.argsort(-dist)]:
            b = boxes[i]
            cy_, sy_ = math.cos(b["yaw"]), math.sin(b["yaw"])
            rel = cam_g - np.array([b["x"], b["y"], b["height"] / 2])
            du, dv = cy_ * rel[0] + sy_ * rel[1], -sy_ * rel[0] + cy_ * rel[1]
            vis = (du > b["length"] / 2, du < -b["length"] / 2, dv > b["width"] / 2, dv < -b["width"] / 2,
                   rel[2] > b["height"] / 2, rel[2] < -b["height"] / 2)
            for idx, shade, v in zip(FACES, FACE_SHADE, vis):
                if not v:
                    continue
                face = pc[i, list(idx)]
                if (face[:, 2] < 0.2).any():
                    face = _clip_near(face, 0.2)
                    if len(face) < 3:
                        continue
                f_uv = face[:, :2] / face[:, 2:3] * cam.K[0, 0] + cam.K[:2, 2]
                f_uv = np.clip(f_uv, -4 * cam.width, 5 * cam.width)
                colour = tuple(int(min(255, ch * shade)) for ch in b["colour"])
                cv2.fillConvexPoly(img, np.round(f_uv * 4).astype(np.int32), colour, lineType=cv2.LINE_AA, shift=2)


# corner order: bottom (0..3) then top (4..7), each CCW from (+l, +w)
FACES = ((0, 3, 7, 4), (1, 2, 6, 5), (0, 1, 5, 4), (3, 2, 6, 7), (4, 5, 6, 7), (0, 1, 2, 3))


def cuboid_corners(b: dict) -> np.ndarray:
    """8 global corners [8, 3] of a box dict (bottom at z = 0)."""
    c, s = math.cos(b["yaw"]), math.sin(b["yaw"])
    hl, hw = b["length"] / 2, b["width"] / 2
    u = np.array([1, -1, -1, 1]) * hl
    v = np.array([1, 1, -1, -1]) * hw
    x = b["x"] + c * u - s * v
    y = b["y"] + s * u + c * v
    z0 = np.zeros(4)
    return np.concatenate([np.stack([x, y, z0], 1), np.stack([x, y, z0 + b["height"]], 1)])


def _clip_near(poly: np.ndarray, z_near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a 3D polygon [K, 3] to z >= z_near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= z_near, b[2] >= z_near
        if ina:
            out.append(a)
        if ina != inb:
            t = (z_near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out)


def project_box(b: dict, cam: Camera, ego_xy, ego_yaw: float) -> tuple[float, float, float, float] | None:
    """Pixel bbox (u0, v0, u1, v1) of a box dict's corners in ``cam``, or None if behind."""
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    Rge = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    pe = (cuboid_corners(b) - np.array([ego_xy[0], ego_xy[1], 0.0])) @ Rge.T
    pc = (pe - cam.t) @ cam.R
    if (pc[:, 2] < 0.2).any():
        return None
    uv = pc @ cam.K.T
    uv = uv[:, :2] / uv[:, 2:3]
    return float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())


def render_frame(world: World, image_size: tuple[int, int], ego_xy, ego_yaw: float, boxes: list[dict],
                 seed: int = 0, raster: BevRaster | None = None) -> dict[str, np.ndarray]:
    """Render the 6 camera images [H, W, 3] (BGR uint8) of a world state.

    Args:
        world: the scene's road network (ground colours).
        image_size: (width, height).
        ego_xy, ego_yaw: global pose of the ego-frame origin (rear axle, on the ground).
        boxes: agent dicts ``x, y, yaw, length, width, height, colour`` (global; bottom at z = 0).
    """
    raster = raster if raster is not None else BevRaster(world, np.random.default_rng(seed))
    st = world.style
    return Renderer(camera_rig(image_size), st.sky_top, st.sky_horizon, st.sky_horizon).render(
        raster, ego_xy, ego_yaw, boxes)
