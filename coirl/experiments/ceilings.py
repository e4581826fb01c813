"""Predictability ceilings of a prepared world: how well simple predictors that see only what a
planner could know (the command, the ego's own motion) forecast the expert's future.

A learned camera planner is judged against these numbers. Each predictor is fitted on the train
split (the split the planner trains on, held-out scenes excluded) and scored on the validation
split's ``fut_valid`` samples with the paper's L2 (ST-P3 averaging of the VAD / ST-P3 evaluation protocol):

==============================  ===================================================================
predictor                       what it knows
==============================  ===================================================================
``mean_cmd``                    the command only: the train mean trajectory per command (baseline)
``mean_cmd_speed``              the command and the current speed, binned in train quintiles (oracle:
                                a camera-only planner is not given the speed)
``const_vel``                   the last observed displacement, repeated (baseline)
``knn_ego_status``              the command and the ego history (last two displacements): the mean
                                future of the ``k`` nearest train samples with the same command
                                (a simple ego-status oracle; what ``model.ego_status: history``
                                could reach without any camera)
==============================  ===================================================================

All functions are numpy, displacements ``[N, n, 2]`` in the lidar frame.
"""

from __future__ import annotations

import numpy as np

DT = 0.5  # s between keyframes


def l2_avg(pred: np.ndarray, expert: np.ndarray) -> np.ndarray:
    """Per-sample L2 avg (ST-P3): mean over k = 1, 2, 3 s of the mean over steps 1..2k of the
    position error. ``pred, expert [N, n, 2]`` displacements -> ``[N]`` metres."""
    err = np.linalg.norm(np.cumsum(pred, 1) - np.cumsum(expert, 1), axis=-1)  # [N, n]
    return np.mean([err[:, : 2 * k].mean(1) for k in (1, 2, 3)], axis=0)


def mean_per_command(cmd_tr: np.ndarray, fut_tr: np.ndarray, cmd: np.ndarray) -> np.ndarray:
    """The train mean trajectory of each sample's command: ``[N, n, 2]``."""
    overall = fut_tr.mean(0)
    table = np.stack([fut_tr[cmd_tr == c].mean(0) if (cmd_tr == c).any() else overall for c in range(3)])
    return table[cmd]


def mean_per_command_speed(cmd_tr, his_tr, fut_tr, cmd, his, bins: int = 5) -> np.ndarray:
    """Mean train future per (command, current-speed quantile bin); empty cells fall back to the
    command's mean. ``his [N, 2, 2]``: the current speed is ``||his[:, -1]|| / DT``."""
    v_tr, v = np.linalg.norm(his_tr[:, -1], axis=-1), np.linalg.norm(his[:, -1], axis=-1)
    edges = np.quantile(v_tr, np.linspace(0, 1, bins + 1)[1:-1])
    b_tr, b = np.digitize(v_tr, edges), np.digitize(v, edges)
    out = mean_per_command(cmd_tr, fut_tr, cmd)
    for c in range(3):
        for k in range(bins):
            sel_tr = (cmd_tr == c) & (b_tr == k)
            if sel_tr.any():
                out[(cmd == c) & (b == k)] = fut_tr[sel_tr].mean(0)
    return out


def knn_ego_status(cmd_tr, his_tr, fut_tr, cmd, his, k: int = 5) -> np.ndarray:
    """Mean future of the ``k`` train samples of the same command nearest in ego history
    (``his [N, 2, 2]`` flattened, Euclidean)."""
    out = mean_per_command(cmd_tr, fut_tr, cmd)
    f_tr, f = his_tr.reshape(len(his_tr), -1), his.reshape(len(his), -1)
    for c in range(3):
        sel_tr, sel = np.flatnonzero(cmd_tr == c), np.flatnonzero(cmd == c)
        if len(sel_tr) == 0 or len(sel) == 0:
            continue
        d = np.linalg.norm(f[sel][:, None] - f_tr[sel_tr][None], axis=-1)  # [n_c, n_tr_c]
        kk = min(k, len(sel_tr))
        near = np.argsort(d, axis=1)[:, :kk]
        out[sel] = fut_tr[sel_tr][near].mean(1)
    return out


def ceilings(arrays: dict, train_idx: np.ndarray, val_idx: np.ndarray) -> dict[str, float]:
    """Val L2 avg (m) of every predictor of the module docstring, fitted on ``train_idx``.

    ``arrays``: the prepared cache's arrays (``ego_fut_trajs``, ``ego_his_trajs``, ``cmd``,
    ``fut_valid``). Also returns ``n_train`` / ``n_val`` (fut_valid samples used).
    """
    tr = train_idx[arrays["fut_valid"][train_idx].astype(bool)]
    va = val_idx[arrays["fut_valid"][val_idx].astype(bool)]
    if len(tr) == 0 or len(va) == 0:
        raise ValueError(f"ceilings: need fut_valid samples in both splits, got {len(tr)} train, {len(va)} val")
    fut, his, cmd = (arrays["ego_fut_trajs"].astype(np.float64), arrays["ego_his_trajs"].astype(np.float64),
                     arrays["cmd"].astype(np.int64))
    args_tr = (cmd[tr], his[tr], fut[tr])
    preds = {
        "mean_cmd": mean_per_command(cmd[tr], fut[tr], cmd[va]),
        "mean_cmd_speed": mean_per_command_speed(*args_tr, cmd[va], his[va]),
        "const_vel": np.repeat(his[va][:, -1:], fut.shape[1], axis=1),
        "knn_ego_status": knn_ego_status(*args_tr, cmd[va], his[va]),
    }
    out = {name: float(l2_avg(p, fut[va]).mean()) for name, p in preds.items()}
    out.update(n_train=float(len(tr)), n_val=float(len(va)))
    return out


def format_ceilings(values: dict[str, float]) -> str:
    """A small text table of :func:`ceilings`' output."""
    rows = [f"{'predictor (fit on train, scored on val)':<44}{'L2 avg (m)':>10}"]
    for name in ("mean_cmd", "mean_cmd_speed", "const_vel", "knn_ego_status"):
        rows.append(f"{name:<44}{values[name]:>10.3f}")
    rows.append(f"samples: {int(values['n_train'])} train, {int(values['n_val'])} val (fut_valid)")
    return "\n".join(rows)
