"""Per-iteration learning-rate schedule of LAW / CoIRL-AD (the releases' warm-up + cosine).

Linear warm-up from ``warmup_ratio`` to 1 over ``warmup_steps`` iterations, then
cosine annealing down to ``min_lr_ratio`` at ``total_steps``.
"""

from __future__ import annotations

import math


def warmup_cosine(
    step: int, total_steps: int, warmup_steps: int = 500, warmup_ratio: float = 1.0 / 3.0, min_lr_ratio: float = 1e-3
) -> float:
    """The multiplier of the base learning rate at iteration ``step`` (0-based)."""
    if warmup_steps > 0 and step < warmup_steps:
        return warmup_ratio + (1.0 - warmup_ratio) * step / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, max(0.0, (step - warmup_steps) / span))
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
