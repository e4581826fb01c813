"""The paper's analysis signals (section 5.1): critic values of imagined states,
V(s), the L2 gap between the IL and RL mean trajectories, sigma statistics, and every other scalar
the RL side reports (rewards, the instruments of :mod:`coirl.rl.instruments`).

Logged to TensorBoard every ``every_n_steps`` iterations and kept as a history
that is written to ``<log_dir>/diagnostics.json`` at the end of fit (atomic), so
the results runner can plot it.
"""

from __future__ import annotations

import json
import os
from typing import Any

import lightning.pytorch as pl
import torch

from coirl.atomic import atomic_write_text


def trajectory_gap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean over steps of ||pos_a - pos_b||; displacements ``[B, n, 2]`` -> ``[B]``."""
    return (a.cumsum(1) - b.cumsum(1)).norm(dim=-1).mean(-1)


class CompetitionDiagnostics(pl.Callback):
    def __init__(self, every_n_steps: int = 10) -> None:
        self.every_n_steps = every_n_steps
        self.history: list[dict[str, Any]] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if (trainer.global_step - 1) % self.every_n_steps != 0:  # iterations 1, 1 + n, 1 + 2n, ...
            return
        plans, sigma, diag = outputs["plans"], outputs["sigma"], outputs.get("diag", {})
        row: dict[str, float] = {"step": float(trainer.global_step)}
        if "il" in plans and "rl" in plans:
            row["il_rl_gap"] = float(trajectory_gap(plans["il"], plans["rl"]).mean())
        for k, v in diag.items():  # the RL side's scalars: values, rewards, the instruments (coirl.rl.instruments)
            row[k] = float(v)
        for name, s in sigma.items():
            row[f"sigma_mean_{name}"] = float(s.mean())
            row[f"sigma_min_{name}"] = float(s.min())
            row[f"sigma_max_{name}"] = float(s.max())
        self.history.append(row)
        pl_module.log_dict({f"diag/{k}": v for k, v in row.items() if k != "step"}, on_step=True, on_epoch=False)

    def on_fit_end(self, trainer, pl_module) -> None:
        log_dir = trainer.log_dir  # a collective under DDP: every rank must ask
        if trainer.is_global_zero and log_dir:
            atomic_write_text(os.path.join(log_dir, "diagnostics.json"), json.dumps(self.history))

    def state_dict(self) -> dict[str, Any]:
        return {"history": list(self.history)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.history = list(state_dict.get("history", []))
