"""The demo preset itself (its first half, 28 of 56 scenes, with images shrunk to 16x16 to keep
the suite fast): each driving command, derived by our own preparation code (VAD rule) from the
written ego poses, covers at least 15% of the keyframes. The first half is the same 28 scenes
as in the full world (plans are drawn scene by scene in order).

Two things the shares do not depend on are skipped, a third of the test's time: the camera
images (every scene renders through :func:`render_setup.scene_renderer`, here one that writes
black 16x16 images; the real one draws from its own generator, ``default_rng([seed, 99])``, which
nothing of the simulation reads) and the cache's map rasters (``map_layers`` and
``fallback_layers`` empty: the command comes from the ego poses alone, ``prepare.ego_offsets``)."""

from __future__ import annotations

import sys

import numpy as np

from coirl.datamodules import prepare
from coirl.datamodules.cache import load_cache
from coirl.datamodules.schema import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT
from coirl.datamodules.synth import synthesize
from coirl.datamodules.synth.render_setup import SceneRenderer
from coirl.datamodules.synth.rig import camera_rig


class _BlackImages:
    """A renderer's ``render`` that draws nothing: a black image per camera."""

    def __init__(self, image_size: tuple[int, int], channels: tuple[str, ...]) -> None:
        self.image = np.zeros((image_size[1], image_size[0], 3), np.uint8)
        self.channels = channels

    def render(self, raster, ego_xy, ego_yaw, boxes) -> dict[str, np.ndarray]:
        return {ch: self.image for ch in self.channels}


def _unrendered(world, seed, image_size, categories, channels=None) -> SceneRenderer:
    channels = tuple(camera_rig(tuple(image_size))) if channels is None else tuple(channels)
    return SceneRenderer(None, _BlackImages(tuple(image_size), channels), [(0, 0, 0)] * len(categories), channels)


def test_demo_preset_command_shares(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[synthesize.__module__], "scene_renderer", _unrendered)  # (forked workers too)
    root = synthesize(tmp_path / "demo", preset="demo", seed=0, scenes=28, image_size=(16, 16), workers=2)
    cache = load_cache(prepare(root, "v1.0-synth", tmp_path / "cache", progress=False, check_images=False,
                               map_layers=[], fallback_layers=[]))
    cmd = np.asarray(cache.arrays["cmd"])
    shares = {c: float((cmd == c).mean()) for c in (CMD_RIGHT, CMD_LEFT, CMD_STRAIGHT)}
    assert len(cmd) == 28 * 28
    assert min(shares.values()) >= 0.15, shares
