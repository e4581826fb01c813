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
    """At the end of fit every rank contributes its weight digest; rank 0 writes them all."""

    def __init__(self, out: str) -> None:
        self.out = out

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        comp = next(c for c in trainer.callbacks if type(c).__name__ == "Competition")
        mine = {"rank": trainer.global_rank, "digest": state_digest(pl_module), "comparisons": comp.comparisons,
                "history": comp.history}
        gathered = [None] * trainer.world_size
        torch.distributed.all_gather_object(gathered, mine)
        if trainer.is_global_zero:
            Path(self.out).write_text(json.dumps(gathered))
