"""Animated GIF of a closed-loop run: heading-up BEV beside the front camera, one frame per tick.

BEV (``BEV_PX`` square, ``BEV_M`` metres, the ego in the lower third facing up): the world's
ground raster (asphalt = the drivable area, walkways, markings), the expert's route (yellow),
the agents' boxes in their camera colours, the expert where the log has it (cyan outline),
the ego box (white, red while it overlaps an agent) and its plan (red, 0.5 s dots).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from coirl.datamodules.synth.frames import centre_from_rear
from coirl.datamodules.synth.render_setup import SceneRenderer
from coirl.geometry import EGO_LENGTH, EGO_WIDTH, box_corners, quads_overlap
from coirl.sim.loop import SceneRun

BEV_PX = 240
BEV_M = 60.0
FRAME_MS = 250  # 2x real time (a tick is 0.5 s)
CMD_NAMES = ("right", "left", "straight")


def _view(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """(``A [2, 2]``, ``b [2]``: BEV pixel (u, v) -> global ``A @ (u, v) + b``; the inverse map,
    global xy ``[K, 2]`` -> BEV pixels ``[K, 2]``) for the rear-axle ``pose``."""
    mpp = BEV_M / BEV_PX
    ue, ve = BEV_PX / 2, BEV_PX * 2 / 3
    x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(yaw), math.sin(yaw)

    def to_px(xy: np.ndarray) -> np.ndarray:
        d = np.asarray(xy, float).reshape(-1, 2) - (x, y)
        f, lft = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        return np.stack([ue - lft / mpp, ve - f / mpp], axis=1)

    # world = ego + f (c, s) + l (-s, c), with f = (ve - v) mpp, l = (ue - u) mpp
    A = np.array([[s * mpp, -c * mpp], [-c * mpp, -s * mpp]])  # d(world)/d(u, v)
    b = np.array([x + ve * mpp * c - ue * mpp * s, y + ve * mpp * s + ue * mpp * c])
    return A, b, to_px


def bev_frame(run: SceneRun, sr: SceneRenderer, tick: int) -> np.ndarray:
    """The BEV image ``[BEV_PX, BEV_PX, 3]`` BGR of tick ``tick``."""
    t, cmd, plan = run.plans[tick]
    pose = run.ego[t]
    A, b, to_px = _view(pose)
    r = sr.raster
    # raster pixel = ((world x - x0) / res, (y1 - world y) / res)
    M = np.array([[A[0, 0] / r.res, A[0, 1] / r.res, (b[0] - r.x0) / r.res],
                  [-A[1, 0] / r.res, -A[1, 1] / r.res, (r.y1 - b[1]) / r.res]])
    img = cv2.warpAffine(r.img, M, (BEV_PX, BEV_PX), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(int(v) for v in run.scene.world.style.offroad))

    def poly(xy, colour, fill=True, thick=1):
        p = np.round(to_px(xy) * 4).astype(np.int32)
        if fill:
            cv2.fillConvexPoly(img, p, colour, lineType=cv2.LINE_AA, shift=2)
        cv2.polylines(img, [p], True, (20, 20, 20) if fill else colour, thick, lineType=cv2.LINE_AA, shift=2)

    route = np.round(to_px(run.scene.route.xy) * 4).astype(np.int32)
    cv2.polylines(img, [route], False, (0, 215, 255), 1, lineType=cv2.LINE_AA, shift=2)
    tr = run.tracks
    for i in np.flatnonzero(tr.present[:, t]):
        poly(box_corners(tr.x[i, t], tr.y[i, t], tr.yaw[i, t], tr.size[i, 0], tr.size[i, 1]), sr.colours[i])
    e = run.scene.expert
    poly(box_corners(e.x[t], e.y[t], e.yaw[t], EGO_LENGTH, EGO_WIDTH), (255, 255, 0), fill=False)
    cx, cy = centre_from_rear(*pose[:3])
    eb = box_corners(cx, cy, pose[2], EGO_LENGTH, EGO_WIDTH)
    hit = tr.n_agents > 0 and bool((quads_overlap(eb[None], box_corners(tr.x[:, t], tr.y[:, t], tr.yaw[:, t],
                                                                         tr.size[:, 0], tr.size[:, 1]))
                                    & tr.present[:, t]).any())
    poly(eb, (60, 60, 255) if hit else (255, 255, 255))
    pp = np.round(to_px(plan) * 4).astype(np.int32)
    cv2.polylines(img, [pp], False, (40, 40, 230), 2, lineType=cv2.LINE_AA, shift=2)
    for q in pp[1:]:
        cv2.circle(img, tuple(int(v) for v in q), 8, (40, 40, 230), -1, lineType=cv2.LINE_AA, shift=2)
    txt = f"{run.scene.name} t={t / 10:.1f}s v={pose[3]:.1f}m/s {CMD_NAMES[cmd]}"
    cv2.putText(img, txt, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_gif(run: SceneRun, sr: SceneRenderer, path: str | Path) -> Path:
    """One frame per tick: BEV | front camera (``run.front``, scaled to the BEV's height)."""
    from PIL import Image

    frames = []
    for i in range(len(run.plans)):
        bev = bev_frame(run, sr, i)
        if i < len(run.front):
            f = run.front[i]
            w = int(round(f.shape[1] * BEV_PX / f.shape[0]))
            interp = cv2.INTER_AREA if f.shape[0] > BEV_PX else cv2.INTER_NEAREST
            bev = np.concatenate([bev, cv2.resize(f, (w, BEV_PX), interpolation=interp)], axis=1)
        rgb = Image.fromarray(np.ascontiguousarray(bev[:, :, ::-1]))
        frames.append(rgb.quantize(256, method=Image.Quantize.FASTOCTREE))  # 10x faster than GIF's median cut
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if frames:
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=FRAME_MS, loop=0, optimize=False)
    return path
