"""Sets the actors' waypoint self-attention masks (paper s.3.2, Table "causality").

``none``: no waypoint attention (LAW); ``ar``: forward causal, step i sees j <= i;
``inverse``: backward planning, step i sees j >= i.
"""

from __future__ import annotations

import lightning.pytorch as pl

from coirl.model.actor import MASKS


class CausalMask(pl.Callback):
    """``CausalMask(il="none", rl="inverse")``; ``None`` leaves an actor's mask as configured."""

    def __init__(self, il: str | None = None, rl: str | None = None) -> None:
        for name, kind in (("il", il), ("rl", rl)):
            if kind is not None and kind not in MASKS:
                raise ValueError(f"CausalMask.{name}={kind!r} is not one of {', '.join(MASKS)}")
        self.masks = {"il": il, "rl": rl}

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        for name, kind in self.masks.items():
            if kind is None:
                continue
            if name not in pl_module.actors:
                raise ValueError(
                    f"CausalMask.{name}={kind!r}: the module has no {name!r} actor (actors: {list(pl_module.actors)})"
                )
            pl_module.actors[name].set_mask(kind)
            pl_module.hparams[f"{name}_mask"] = kind  # checkpoints remember the mask
