"""Predictability ceilings (coirl.experiments.ceilings) on hand-built arrays with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from coirl.experiments.ceilings import ceilings, l2_avg


def _arrays():
    # 4 train samples (2 per command 2 / straight, 2 per command 0 / right), 2 val samples
    v = np.array([1.0, 3.0, 2.0, 2.0, 1.0, 3.0])  # m per 0.5 s, forward (y)
    cmd = np.array([2, 2, 0, 0, 2, 2])
    fut = np.zeros((6, 6, 2))
    fut[:, :, 1] = v[:, None]
    fut[2:4, :, 0] = 0.5  # the right-turn samples drift right
    his = np.zeros((6, 2, 2))
    his[:, :, 1] = v[:, None]
    return {"ego_fut_trajs": fut, "ego_his_trajs": his, "cmd": cmd, "fut_valid": np.ones(6, bool)}


def test_l2_avg_stp3():
    pred, exp = np.zeros((1, 6, 2)), np.zeros((1, 6, 2))
    exp[0, :, 1] = 1.0  # position error t at step t
    # L2@1s = mean(1, 2) = 1.5, @2s = mean(1..4) = 2.5, @3s = mean(1..6) = 3.5
    assert l2_avg(pred, exp)[0] == pytest.approx((1.5 + 2.5 + 3.5) / 3)


def test_ceilings_known_values():
    a = _arrays()
    out = ceilings(a, np.arange(4), np.arange(4, 6))
    # the straight mean moves 2 m per step; val moves 1 and 3: per-step error 1 m cumulated
    assert out["mean_cmd"] == pytest.approx((1.5 + 2.5 + 3.5) / 3)
    assert out["const_vel"] == pytest.approx(0.0)  # constant speeds: constant velocity is exact
    assert out["knn_ego_status"] == pytest.approx(1.0 * (1.5 + 2.5 + 3.5) / 3)  # k=5 > 2 neighbours: the mean
    assert out["mean_cmd_speed"] <= out["mean_cmd"] + 1e-9
    assert (out["n_train"], out["n_val"]) == (4.0, 2.0)


def test_ceilings_needs_samples():
    a = _arrays()
    a["fut_valid"][4:] = False
    with pytest.raises(ValueError, match="fut_valid"):
        ceilings(a, np.arange(4), np.arange(4, 6))
