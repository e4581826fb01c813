"""Callbacks used inside the 2-rank DDP test (importable by spawned ranks)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import lightning.pytorch as pl
import torch


def state_digest(module: torch.nn.Module) -> str:
    """SHA-256 over every parameter (the reference critic included) and every buffer except
    BatchNorm running statistics, bit for bit. (BatchNorm statistics are rank-local under
    plain DDP unless ``sync_batchnorm``; parameters are what DDP and the callbacks keep equal.)"""
    h = hashlib.sha256()
    bn = ("running_mean", "running_var", "num_batches_tracked")
    for k, v in sorted(module.state_dict().items()):
        if k.endswith(bn):
            continue
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class RankDigests(pl.Callback):
    """At the end of fit every rank contributes its weight digest (and the competition's record,
    if there is one); rank 0 writes them all. ``watch`` names submodules whose digest is also
    recorded after every training step (``steps``: one list of digests per step)."""

    def __init__(self, out: str, watch: tuple[str, ...] = ()) -> None:
        self.out = out
        self.watch = watch
        self.steps: list[list[str]] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.watch:
            self.steps.append([state_digest(getattr(pl_module, name)) for name in self.watch])

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        comp = next((c for c in trainer.callbacks if type(c).__name__ == "Competition"), None)
        mine = {"rank": trainer.global_rank, "digest": state_digest(pl_module), "steps": self.steps,
                "comparisons": comp.comparisons if comp else None, "history": comp.history if comp else None}
        gathered = [None] * trainer.world_size
        torch.distributed.all_gather_object(gathered, mine)
        if trainer.is_global_zero:
            Path(self.out).write_text(json.dumps(gathered))
