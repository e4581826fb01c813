"""Reference planners printed beside every model (issue: LAW baseline, metrics).

Both return per-step displacements ``[B, n, 2]`` in the lidar frame.
"""

from __future__ import annotations

from torch import Tensor


def constant_velocity(ego_his_trajs: Tensor, n_steps: int = 6) -> Tensor:
    """Repeat the last observed displacement: ``[B, 2, 2]`` history -> ``[B, n, 2]``."""
    return ego_his_trajs[:, -1:, :].expand(-1, n_steps, -1).clone()


def mean_per_command(cmd: Tensor, table: Tensor) -> Tensor:
    """Training-set mean trajectory of the sample's command.

    cmd: ``[B, 3]`` one-hot; table: ``[3, n, 2]`` mean displacements per command.
    """
    return table[cmd.argmax(-1)]

