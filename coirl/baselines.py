"""Reference planners printed beside every model (issue: LAW baseline, metrics).

Both return per-step displacements ``[B, n, 2]`` in the lidar frame.
"""

from __future__ import annotations

import torch
from torch import Tensor


def constant_velocity(ego_his_trajs: Tensor, n_steps: int = 6) -> Tensor:
    """Repeat the last observed displacement: ``[B, 2, 2]`` history -> ``[B, n, 2]``."""
    return ego_his_trajs[:, -1:, :].expand(-1, n_steps, -1).clone()


def mean_per_command(cmd: Tensor, table: Tensor) -> Tensor:
    """Training-set mean trajectory of the sample's command.

    cmd: ``[B, 3]`` one-hot; table: ``[3, n, 2]`` mean displacements per command.
    """
    return table[cmd.argmax(-1)]


def mean_trajectory_table(trajs: Tensor, masks: Tensor, cmds: Tensor) -> Tensor:
    """Per-command mean of expert displacements over fut_valid samples.

    trajs ``[N, n, 2]``, masks ``[N, n]``, cmds ``[N, 3]`` -> ``[3, n, 2]`` (zeros for an unseen command).
    """
    out = torch.zeros(3, trajs.shape[1], 2, dtype=trajs.dtype)
    valid = masks.all(-1)
    idx = cmds.argmax(-1)
    for c in range(3):
        sel = valid & (idx == c)
        if sel.any():
            out[c] = trajs[sel].mean(0)
    return out
