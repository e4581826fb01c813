"""The actors' waypoint self-attention masks (paper s.3.2, Table "causality").

``none``: no waypoint attention (LAW); ``ar``: forward causal, step i sees j <= i;
``inverse``: backward planning, step i sees j >= i.

In a config this is the ``causal_mask:`` group (``coirl.lightning_cli``), the one place a row
sets its masks: ``causal_mask.il`` / ``causal_mask.rl`` are linked to ``model.il_mask`` /
``model.rl_mask``, so the actors are built with their masks and :meth:`CausalMask.setup`
finds them set. Used on its own (a Trainer built in Python), ``setup`` sets the masks of a
module built otherwise; a newly built attention is then freshly initialised (call it before the
optimisers exist, as ``setup`` does).
"""

from __future__ import annotations

import lightning.pytorch as pl

from coirl.config import UserError
from coirl.model.actor import MASKS


class CausalMask(pl.Callback):
    """``CausalMask(il="none", rl="inverse")``; ``None`` leaves an actor's mask as built. An
    actor the strategy does not have (the RL actor of LAW) is skipped."""

    def __init__(self, il: str | None = "none", rl: str | None = "inverse") -> None:
        for name, kind in (("il", il), ("rl", rl)):
            if kind is not None and kind not in MASKS:
                raise UserError(f"CausalMask.{name}={kind!r} is not one of {', '.join(MASKS)}")
        self.masks = {"il": il, "rl": rl}

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        for name, kind in self.masks.items():
            if kind is None or name not in pl_module.actors:
                continue
            if pl_module.actors[name].mask != kind:
                pl_module.actors[name].set_mask(kind)
                pl_module.hparams[f"{name}_mask"] = kind  # checkpoints remember the mask
