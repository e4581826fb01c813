"""The training iterations' randomness, made a function of (seed, iteration, rank): exact resume.

Group sampling, dropout and anything else a training iteration draws come from the global torch,
numpy and Python RNGs. Between a checkpoint and the next iteration other consumers draw from
them too (a validation or held-out DataLoader's base seed, for example), and a resumed run does
not repeat those draws exactly, so a restored RNG state alone does not make a resumed run
continue the uninterrupted one. :class:`RNGState` therefore seeds the three RNGs at the start of
every training iteration from ``(base, global_step, global_rank)``: what iteration k draws, and
everything after it until iteration k + 1, depends on k only. ``base`` is the run's seed
(``seed_everything``, the env ``PL_GLOBAL_SEED``; a random one, kept in the checkpoint, when
the run has none).
"""

from __future__ import annotations

import os
import random
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch

OLD_KEY = "coirl_rng"  # checkpoints written before this callback kept the global state under this key


def iteration_seed(base: int, step: int, rank: int) -> int:
    """A 63-bit seed for iteration ``step`` of rank ``rank`` of a run seeded ``base``
    (an integer hash: neighbouring steps and ranks get unrelated streams)."""
    x = (int(base) * 0x9E3779B97F4A7C15 + int(step) * 0xBF58476D1CE4E5B9 + int(rank) * 0x94D049BB133111EB) % 2**64
    x ^= x >> 31
    x = (x * 0xD6E8FEB86659FD93) % 2**64
    return x >> 1


def seed_all(seed: int) -> None:
    """Seed torch (every device), numpy and Python's ``random`` with ``seed``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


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
    """Seeds every training iteration from ``(base, global_step, global_rank)`` (module docstring);
    keeps ``base`` and the global RNG state in checkpoints."""

    def __init__(self) -> None:
        self.base: int | None = None

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if self.base is None:
            env = os.environ.get("PL_GLOBAL_SEED")
            self.base = int(env) if env is not None else int.from_bytes(os.urandom(7), "little")

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        seed_all(iteration_seed(self.base, trainer.global_step, trainer.global_rank))

    def state_dict(self) -> dict[str, Any]:
        return {"base": self.base, **rng_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.base = state_dict.get("base", self.base)
        set_rng_state(state_dict)

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        if OLD_KEY in checkpoint and type(self).__qualname__ not in checkpoint.get("callbacks", {}):
            set_rng_state(checkpoint[OLD_KEY])
