"""What one scene is rendered with, and which agents a frame draws.

:func:`scene_renderer` sets up a scene's rendering as the generator always has: from the
scene's seeded generator (``default_rng([plan seed, 99])``) it draws first the ground raster's
texture (:class:`~coirl.datamodules.synth.cameras.BevRaster`), then one colour tint per agent
(scene order), and it builds a :class:`~coirl.datamodules.synth.cameras.Renderer` over the
rig's cameras. :func:`frame_boxes` keeps the agents within :data:`BOX_RANGE` of the lidar.
The generator renders every keyframe with these, and the closed loop (:mod:`coirl.sim.render`)
re-renders the scene at its own ego poses with the same, then passes each image through the
JPEG codec at :data:`JPEG_QUALITY`, that of the camera files: the planner sees in closed loop
what it was trained on.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from coirl.datamodules.synth.cameras import CLASS_COLOURS, BevRaster, Renderer
from coirl.datamodules.synth.rig import camera_rig
from coirl.datamodules.synth.world import World

JPEG_QUALITY = 90  # cv2.IMWRITE_JPEG_QUALITY of the camera files
BOX_RANGE = 130.0  # m: agents farther than this from the lidar are not drawn


@dataclass
class SceneRenderer:
    """A scene's ground raster, renderer (``channels`` of the rig) and agent colours ``[A]`` (BGR)."""

    raster: BevRaster
    renderer: Renderer
    colours: list[tuple[int, int, int]]
    channels: tuple[str, ...]


def scene_renderer(world: World, seed: int, image_size: tuple[int, int], categories: Sequence[str],
                   channels: Sequence[str] | None = None) -> SceneRenderer:
    """The rendering set-up of a scene (module docstring).

    Args:
        world: the scene's road network.
        seed: the scene plan's seed.
        image_size: ``(W, H)`` of the camera images.
        categories: the agents' categories, in scene order (one tint is drawn per agent).
        channels: the cameras to render (default: all of the rig, in its order).
    """
    rng = np.random.default_rng([seed, 99])
    rig = camera_rig(tuple(image_size))
    channels = tuple(rig) if channels is None else tuple(channels)
    st = world.style
    raster = BevRaster(world, rng)
    renderer = Renderer({ch: rig[ch] for ch in channels}, st.sky_top, st.sky_horizon, st.sky_horizon)
    tint = [float(rng.uniform(0.8, 1.15)) for _ in categories]
    colours = [tuple(int(min(255, c * k)) for c in CLASS_COLOURS[cat]) for cat, k in zip(categories, tint)]
    return SceneRenderer(raster, renderer, colours, channels)


def frame_boxes(agents: Iterable[tuple[int, float, float, float, Sequence[float]]],
                colours: Sequence[tuple[int, int, int]], lidar: Sequence[float]) -> list[dict]:
    """The box dicts a frame draws (:meth:`Renderer.render`'s ``boxes``).

    Args:
        agents: ``(index, x, y, yaw, (length, width, height))`` of each agent present in the
            frame (box centre, global), in scene order.
        colours: the scene's agent colours (:attr:`SceneRenderer.colours`), by index.
        lidar: the lidar origin ``[2]`` (global): agents within :data:`BOX_RANGE` of it are kept.
    """
    boxes = []
    for i, x, y, yaw, (length, width, height) in agents:
        ax, ay = float(x), float(y)
        if math.hypot(ax - lidar[0], ay - lidar[1]) < BOX_RANGE:
            boxes.append({"x": ax, "y": ay, "yaw": float(yaw), "length": float(length), "width": float(width),
                          "height": float(height), "colour": colours[i]})
    return boxes
