"""The six cameras at a closed-loop ego pose, as the world renders and stores them.

:func:`scene_renderer` builds what :func:`coirl.datamodules.synth.generate.generate_scene` builds
for a scene (the same ``BevRaster`` with its ground texture, the same per-agent colour tints,
drawn from the same seeded generator, and a :class:`Renderer` over the world's rig);
:func:`render_views` draws the agents present at a step around a given ego pose (as
``generate_scene``: within 130 m of the lidar) and passes each image through the JPEG
encoder at the quality of the world's camera files, so the planner sees what it was trained on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from coirl.datamodules.schema import CAMERAS
from coirl.datamodules.synth.cameras import CLASS_COLOURS, BevRaster, Renderer
from coirl.datamodules.synth.frames import lidar_xy
from coirl.datamodules.synth.rig import camera_rig
from coirl.sim.agents import AgentTracks
from coirl.sim.scenes import SimScene

JPEG_QUALITY = 90  # generate_scene writes the camera files with cv2.IMWRITE_JPEG_QUALITY 90
BOX_RANGE = 130.0  # m: generate_scene draws the agents within this distance of the lidar


@dataclass
class SceneRenderer:
    """A scene's ground raster, renderer (``channels`` of the rig) and agent colours ``[A]``."""

    raster: BevRaster
    renderer: Renderer
    colours: list[tuple[int, int, int]]
    channels: tuple[str, ...]


def scene_renderer(scene: SimScene, channels: tuple[str, ...] = CAMERAS) -> SceneRenderer:
    """The renderer of ``scene`` (the generator's random draws, in its order)."""
    rng = np.random.default_rng([scene.plan.seed, 99])
    rig = camera_rig(tuple(scene.plan.image_size))
    st = scene.world.style
    raster = BevRaster(scene.world, rng)
    renderer = Renderer({ch: rig[ch] for ch in channels}, st.sky_top, st.sky_horizon, st.sky_horizon)
    tint = [float(rng.uniform(0.8, 1.15)) for _ in range(len(scene.agents))]
    colours = [tuple(int(min(255, c * tint[i])) for c in CLASS_COLOURS[m.category]) for i, m in enumerate(scene.movers)]
    return SceneRenderer(raster, renderer, colours, tuple(channels))


def frame_boxes(sr: SceneRenderer, tracks: AgentTracks, t: int, pose: tuple[float, float, float]) -> list[dict]:
    """Box dicts of the agents present at step ``t`` within :data:`BOX_RANGE` of the lidar."""
    lx, ly = lidar_xy(*pose)
    boxes = []
    for i in np.flatnonzero(tracks.present[:, t]):
        ax, ay = float(tracks.x[i, t]), float(tracks.y[i, t])
        if math.hypot(ax - lx, ay - ly) < BOX_RANGE:
            L, W, H = tracks.size[i]
            boxes.append({"x": ax, "y": ay, "yaw": float(tracks.yaw[i, t]), "length": float(L), "width": float(W),
                          "height": float(H), "colour": sr.colours[i]})
    return boxes


def jpeg_roundtrip(img: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """``img`` BGR uint8 ``[H, W, 3]`` encoded and decoded as the world's camera files are."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def render_views(sr: SceneRenderer, tracks: AgentTracks, t: int, pose: tuple[float, float, float],
                 jpeg: bool = True) -> dict[str, np.ndarray]:
    """BGR uint8 images ``[H, W, 3]`` per channel at the rear-axle ``pose`` with the agents of step ``t``."""
    imgs = sr.renderer.render(sr.raster, (pose[0], pose[1]), pose[2], frame_boxes(sr, tracks, t, pose))
    return {ch: jpeg_roundtrip(im) for ch, im in imgs.items()} if jpeg else imgs
