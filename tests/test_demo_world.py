"""The demo preset itself (its first half, 28 of 56 scenes, with images shrunk to 16x16 to keep
the suite fast): each driving command, derived by our own preparation code (VAD rule) from the
written ego poses, covers at least 15% of the keyframes. The first half is the same 28 scenes
as in the full world (plans are drawn scene by scene in order)."""

from __future__ import annotations

import numpy as np

from coirl.datamodules import prepare
from coirl.datamodules.cache import load_cache
from coirl.datamodules.schema import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT
from coirl.datamodules.synth import synthesize


def test_demo_preset_command_shares(tmp_path):
    root = synthesize(tmp_path / "demo", preset="demo", seed=0, scenes=28, image_size=(16, 16), workers=2)
    cache = load_cache(prepare(root, "v1.0-synth", tmp_path / "cache", progress=False, check_images=False))
    cmd = np.asarray(cache.arrays["cmd"])
    shares = {c: float((cmd == c).mean()) for c in (CMD_RIGHT, CMD_LEFT, CMD_STRAIGHT)}
    assert len(cmd) == 28 * 28
    assert min(shares.values()) >= 0.15, shares
