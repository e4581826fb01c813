"""``coirl test``'s report: the paper's table (L2 and collision at 1/2/3 s, average, L2 x Col)
for every actor and baseline, printed, and the test JSON (summary + per-sample predictions).

The per-sample part follows the prediction-file format that ``coirl data longtail`` reads
(:mod:`coirl.datamodules.longtail`). Under DDP the per-sample records of every rank are
gathered; rank 0 prints and writes.
"""

from __future__ import annotations

import os
from typing import Any

import lightning.pytorch as pl
import torch

from coirl.atomic import atomic_write_json
from coirl.datamodules.longtail import FORMAT as PREDICTIONS_FORMAT

COLUMNS = ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "Col_1s", "Col_2s", "Col_3s", "Col_avg", "L2xCol")
ROW_NAMES = {
    "il": "IL actor",
    "rl": "RL actor",
    "const_vel": "baseline: constant velocity",
    "mean_cmd": "baseline: mean trajectory per command",
}


def format_table(table: dict[str, dict[str, float]], deploy: str | None = None) -> str:
    """Rows: model or actor; columns: L2 (m) 1s/2s/3s/avg, Col (%) 1s/2s/3s/avg, L2 x Col."""
    head = f"{'planner':<40}" + "".join(f"{c:>9}" for c in COLUMNS)
    lines = [head, "-" * len(head)]
    order = [k for k in ("il", "rl") if k in table] + [k for k in table if k not in ("il", "rl")]
    for name in order:
        row = table[name]
        label = ROW_NAMES.get(name, name) + (" (deployed)" if name == deploy else "")
        lines.append(f"{label:<40}" + "".join(f"{row.get(c, float('nan')):>9.3f}" for c in COLUMNS))
    for base, what in (("mean_cmd", "the mean trajectory per command"), ("const_vel", "constant velocity")):
        if base not in table:
            continue
        for name in ("il", "rl"):
            if name in table:
                beats = table[name]["L2_avg"] < table[base]["L2_avg"]
                lines.append(
                    f"{ROW_NAMES[name]} {'beats' if beats else 'does not beat'} {what} on L2 avg "
                    f"({table[name]['L2_avg']:.3f} vs {table[base]['L2_avg']:.3f} m)"
                )
    n = next(iter(table.values()), {}).get("count")
    if n is not None:
        lines.append(f"samples (fut_valid): {int(n)}")
    return "\n".join(lines)


def write_test_json(path: str, table: dict, records: dict, model: str, hparams: dict | None = None) -> None:
    """Summary table + per-actor per-sample predictions (longtail format), written atomically."""
    doc = {
        "format": PREDICTIONS_FORMAT,
        "model": model,
        "summary": table,
        "actors": records,
        "hparams": hparams or {},
    }
    atomic_write_json(path, doc)


class TestReport(pl.Callback):
    """Collects the per-sample plans and errors of ``test_step`` and, at the end of the test,
    prints the table the module computed (``pl_module.test_table``) and writes the test JSON to
    ``output`` (default ``<log_dir or default_root_dir>/test_results.json``).

    ``test_step`` returns ``{"plans": {name: [B, n, 2]}, "errors": {name: {"l2", "col": [B, n]}}}``.
    """

    def __init__(self, output: str | None = None) -> None:
        self.output = output
        self.records: dict[str, dict[str, Any]] = {}

    def on_test_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.records = {}

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        for name, p in outputs["plans"].items():
            err = outputs["errors"][name]
            rec = self.records.setdefault(name, {})
            pos = p.cumsum(1).cpu()
            for i, tok in enumerate(batch["token"]):
                rec[tok] = {
                    "plan": pos[i].tolist(),
                    "l2": err["l2"][i].cpu().tolist(),
                    "col": [int(c) for c in err["col"][i].cpu().tolist()],
                    "fut_valid": bool(batch["fut_valid_flag"][i]),
                }

    def on_test_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        records = self.records
        if trainer.world_size > 1 and torch.distributed.is_initialized():
            gathered: list = [None] * trainer.world_size
            torch.distributed.all_gather_object(gathered, records)
            records = {}
            for part in gathered:
                for name, rec in part.items():
                    records.setdefault(name, {}).update(rec)
        log_dir = trainer.log_dir  # a collective under DDP: every rank must ask
        if trainer.is_global_zero:
            print(format_table(pl_module.test_table, deploy=pl_module.hparams.deploy_actor))
            path = self.output or os.path.join(log_dir or trainer.default_root_dir, "test_results.json")
            write_test_json(path, pl_module.test_table, records, model=pl_module.hparams.strategy,
                            hparams=dict(pl_module.hparams))
            print(f"test results written to {path}")
