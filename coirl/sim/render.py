"""The six cameras at a closed-loop ego pose, as the world renders and stores them.

:func:`scene_renderer` is the world's own rendering set-up of the scene
(:func:`coirl.datamodules.synth.render_setup.scene_renderer`: the generator's raster, agent
colours and renderer, drawn from its seeded generator in its order); :func:`render_views`
draws the agents present at a step around a given ego pose with the world's box filter
(:func:`~coirl.datamodules.synth.render_setup.frame_boxes`) and passes each image through the
JPEG codec at the quality of the world's camera files, so the planner sees what it was trained on.
"""

from __future__ import annotations

import cv2
import numpy as np

from coirl.datamodules.schema import CAMERAS
from coirl.datamodules.synth.frames import lidar_xy
from coirl.datamodules.synth.render_setup import JPEG_QUALITY, SceneRenderer, frame_boxes
from coirl.datamodules.synth.render_setup import scene_renderer as world_scene_renderer
from coirl.sim.agents import AgentTracks
from coirl.sim.scenes import SimScene


def scene_renderer(scene: SimScene, channels: tuple[str, ...] = CAMERAS) -> SceneRenderer:
    """The world's renderer of ``scene`` for ``channels``."""
    return world_scene_renderer(scene.world, scene.plan.seed, scene.plan.image_size,
                                [m.category for m in scene.movers], channels)


def jpeg_roundtrip(img: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """``img`` BGR uint8 ``[H, W, 3]`` encoded and decoded as the world's camera files are."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def render_views(sr: SceneRenderer, tracks: AgentTracks, t: int, pose: tuple[float, float, float],
                 jpeg: bool = True) -> dict[str, np.ndarray]:
    """BGR uint8 images ``[H, W, 3]`` per channel at the rear-axle ``pose`` with the agents of step ``t``."""
    present = np.flatnonzero(tracks.present[:, t])
    boxes = frame_boxes(((i, tracks.x[i, t], tracks.y[i, t], tracks.yaw[i, t], tracks.size[i]) for i in present),
                        sr.colours, lidar_xy(*pose))
    imgs = sr.renderer.render(sr.raster, (pose[0], pose[1]), pose[2], boxes)
    return {ch: jpeg_roundtrip(im) for ch, im in imgs.items()} if jpeg else imgs
