"""The demo preset itself (tables at full size, images shrunk to 16x16 to save rendering time):
each driving command, derived by our own preparation code (VAD rule) from the written ego
poses, covers at least 15% of the keyframes."""

from __future__ import annotations

import numpy as np

from coirl.datamodules import prepare
from coirl.datamodules.cache import load_cache
from coirl.datamodules.schema import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT
from coirl.datamodules.synth import synthesize


def test_demo_preset_command_shares(tmp_path):
    root = synthesize(tmp_path / "demo", preset="demo", seed=0, image_size=(16, 16), workers=2)
    cache = load_cache(prepare(root, "v1.0-synth", tmp_path / "cache", progress=False, check_images=False))
    cmd = np.asarray(cache.arrays["cmd"])
    shares = {c: float((cmd == c).mean()) for c in (CMD_RIGHT, CMD_LEFT, CMD_STRAIGHT)}
    assert len(cmd) == 56 * 28
    assert min(shares.values()) >= 0.15, shares
