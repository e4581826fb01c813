"""Reference critic as an exponential moving average of the learning critic
(the "two-critic trick", paper s.3.3; the release: ref = 0.9 ref + 0.1 critic)."""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from coirl.config import UserError


class EMACritic(pl.Callback):
    """After every training iteration: ``ref <- decay * ref + (1 - decay) * critic``.

    Inert for a module without a critic (LAW, the RL methods without one: pggs, "w/o wm").
    Deterministic tensor arithmetic, so under DDP every rank computes the same
    reference critic from the same (synchronised) critic.
    """

    def __init__(self, decay: float = 0.9) -> None:
        if not 0.0 <= decay <= 1.0:
            raise UserError(f"EMACritic.decay={decay} must lie in [0, 1]")
        self.decay = decay
        self.updates = 0

    @torch.no_grad()
    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if getattr(pl_module, "critic", None) is None:
            return
        ema_update(pl_module.reference_critic, pl_module.critic, self.decay)
        self.updates += 1

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "updates": self.updates}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.updates = int(state_dict.get("updates", 0))


@torch.no_grad()
def ema_update(reference: torch.nn.Module, source: torch.nn.Module, decay: float) -> None:
    """In place: every parameter ``r = decay * r + (1 - decay) * s``; buffers copied."""
    for r, s in zip(reference.parameters(), source.parameters(), strict=True):
        r.mul_(decay).add_(s.detach(), alpha=1.0 - decay)
    for r, s in zip(reference.buffers(), source.buffers(), strict=True):
        r.copy_(s)
