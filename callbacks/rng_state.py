"""The random-number state of the training process in checkpoints (exact resume).

Group sampling, dropout and augmentation draw from the global torch, numpy and Python RNGs;
the checkpoint keeps their state so a resumed run continues the same streams.
"""

from __future__ import annotations

import random
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch

OLD_KEY = "coirl_rng"  # checkpoints written before this callback kept the state under this key


def rng_state() -> dict[str, Any]:
    """The global RNG states as plain types (checkpoints load with ``weights_only=True``)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "random": random.getstate(),
        "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(cached)],
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    random.setstate(state["random"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))


class RNGState(pl.Callback):
    """Saves the global RNG states with every checkpoint and restores them on resume."""

    def state_dict(self) -> dict[str, Any]:
        return rng_state()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        set_rng_state(state_dict)

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        if OLD_KEY in checkpoint and type(self).__qualname__ not in checkpoint.get("callbacks", {}):
            set_rng_state(checkpoint[OLD_KEY])
