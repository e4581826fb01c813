"""The closed-loop score as a reward (``model.reward.kind: pdm``, coirl/rewards/pdm.py).

- The reward's sub-scores and PDMS equal ``coirl sim``'s metric functions (coirl/sim/metrics.py)
  run on the same ego states against the same agents and drivable area, on hand-made cases: a
  clean straight drive, an at-fault collision with a stopped car ahead, a TTC violation behind
  it, a lane change into oncoming traffic, leaving the road past a barrier (static: nc 0.5),
  a stop (no progress), a harsh brake, and a car hitting the ego from behind (not at fault).
- One training step of configs/coirl.yaml with ``--model.reward.kind pdm`` on the tiny world
  has finite losses and rewards that differ from the default's.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import shapely
import torch

from coirl.datamodules.schema import AGENT_OTHER, AGENT_VEHICLE, BEV_RES, BEV_SIZE
from coirl.datamodules.synth.frames import EGO_BOX_OFFSET
from coirl.geometry import EGO_FORWARD_OFFSET
from coirl.rewards import RewardConfig, compute_rewards, pdm_subscores
from coirl.sim.metrics import (collisions, comfort, drivable_inside, no_collision_score, pdm_score, progress,
                               ttc_violations)

STEP = 0.5
ROAD = (-6.0, -30.0, 3.5, 60.0)  # drivable rectangle in the lidar frame (x right, y forward), m
HISTORY = (0.0, 2.5)  # last past displacement: 5 m/s straight ahead


def _curve(speed: float, yaw_rate: float) -> list[tuple[float, float]]:
    """A left curve at ``speed`` m/s turning ``yaw_rate`` rad/s from straight ahead (past +-pi at the end)."""
    yaws = [math.pi / 2 + yaw_rate * STEP * (i + 0.5) for i in range(6)]
    return [(speed * STEP * math.cos(y), speed * STEP * math.sin(y)) for y in yaws]


def _plans() -> dict[str, list[tuple[float, float]]]:
    """Per-step displacements ``[6, 2]`` of each case."""
    return {
        "straight": [(0.0, 2.5)] * 6,  # 5 m/s: clean without agents, a TTC violation behind the stopped car
        "ram": [(0.0, 5.0)] * 6,  # 10 m/s into the stopped car ahead
        "offroad": [(0.0, 2.5), (0.8, 2.3), (1.6, 2.0), (1.6, 2.0), (1.6, 2.0), (1.6, 2.0)],  # right, past the barrier
        "lane_change": [(-0.3, 2.5), (-0.6, 2.5), (-0.8, 2.5), (-0.8, 2.5), (-0.6, 2.5), (-0.3, 2.5)],
        "stop": [(0.0, 0.0)] * 6,
        "brake": [(0.0, 2.4), (0.0, 1.6), (0.0, 0.8), (0.0, 0.4), (0.0, 0.2), (0.0, 0.1)],
        "curve": _curve(5.6, 0.7),  # comfortable (4.2 m/s^2 lateral), its heading wraps past pi
        "sharp_curve": _curve(6.0, 0.8),  # 5.1 m/s^2 lateral: the one bound it breaks
    }


def _batch() -> dict:
    """Three samples: the logged expert driving ``straight`` with no agents, the same with a stopped
    car 20 m ahead, an oncoming car in the left lane, a barrier on the right, off the road, and a car
    closing in from behind at 9 m/s; then an expert that stays put (EP is 1 below 5 m of expert
    progress), no agents."""
    n, A = 6, 4
    t = torch.arange(1, n + 1, dtype=torch.float32) * STEP
    boxes = torch.zeros(3, A, n, 5)
    boxes[1, 0] = torch.tensor([0.0, 20.0, 4.5, 1.9, math.pi / 2])  # stopped car ahead
    oncoming = torch.stack([torch.full_like(t, -3.5), 30.0 - 8.0 * t, torch.full_like(t, 4.5),
                            torch.full_like(t, 1.9), torch.full_like(t, -math.pi / 2)], -1)
    boxes[1, 1] = oncoming
    boxes[1, 2] = torch.tensor([5.0, 8.0, 0.5, 2.0, math.pi / 2])  # barrier
    boxes[1, 3] = torch.stack([0 * t, -12.0 + 9.0 * t, 0 * t + 4.5, 0 * t + 1.9, 0 * t + math.pi / 2], -1)  # from behind
    cols = torch.arange(BEV_SIZE) * BEV_RES - BEV_SIZE * BEV_RES / 2 + BEV_RES / 2  # cell centres
    x, y = cols[None, :], -cols[:, None]  # row r: y = 50 - (r + 0.5) / 2
    bev = (x >= ROAD[0]) & (x <= ROAD[2]) & (y >= ROAD[1]) & (y <= ROAD[3])
    plans = _plans()
    return {"ego_fut_trajs": torch.tensor([plans["straight"], plans["straight"], plans["stop"]]),
            "ego_fut_masks": torch.ones(3, n), "ego_his_trajs": torch.tensor([[HISTORY, HISTORY]] * 3),
            "agent_fut_boxes": boxes, "agent_fut_masks": torch.ones(3, A, n),
            "agent_valid": torch.tensor([[False] * A, [True] * A, [False] * A]),
            "agent_cls": torch.tensor([[AGENT_VEHICLE] * A, [AGENT_VEHICLE, AGENT_VEHICLE, AGENT_OTHER, AGENT_VEHICLE],
                                       [AGENT_VEHICLE] * A]),
            "drivable_bev": bev[None].expand(3, -1, -1).clone()}


def _headings(d: np.ndarray) -> np.ndarray:
    """Heading of each displacement ``[T, 2]``; still steps keep the previous one (first: pi / 2)."""
    out, yaw = [], math.pi / 2
    for dx, dy in d:
        if math.hypot(dx, dy) > 1e-2:
            yaw = math.atan2(dy, dx)
        out.append(yaw)
    return np.array(out)


def _sim_run(plan: np.ndarray, batch: dict, b: int) -> SimpleNamespace:
    """The :class:`coirl.sim.loop.SceneRun` fields the metrics read, for the ego states of ``plan
    [6, 2]`` at 0, 0.5, .., 3 s (rear-axle poses) against sample ``b``'s agents and road."""
    d = np.concatenate([np.array([HISTORY]), plan])  # [7, 2]
    pos = np.concatenate([np.zeros((1, 2)), plan.cumsum(0)])
    yaw, v = _headings(d), np.linalg.norm(d, axis=1) / STEP
    back = EGO_BOX_OFFSET - EGO_FORWARD_OFFSET  # the rear axle behind the lidar
    ego = np.stack([pos[:, 0] - back * np.cos(yaw), pos[:, 1] - back * np.sin(yaw), yaw, v, 0 * v], 1)
    bx = batch["agent_fut_boxes"][b].double().numpy()  # [A, 6, 5]
    A = bx.shape[0]
    present = np.concatenate([np.zeros((A, 1), bool), (batch["agent_valid"][b, :, None]
                                                        & (batch["agent_fut_masks"][b] > 0)).numpy()], 1)
    pad = lambda a: np.concatenate([a[:, :1], a], 1)  # noqa: E731  step 0: no logged box (absent)
    step_v = np.linalg.norm(np.diff(bx[..., :2], axis=1), axis=-1) / STEP
    tracks = SimpleNamespace(x=pad(bx[..., 0]), y=pad(bx[..., 1]), yaw=pad(bx[..., 4]),
                             v=pad(np.concatenate([step_v[:, :1], step_v], 1)), present=present,
                             size=np.stack([bx[:, 0, 2], bx[:, 0, 3], np.ones(A)], 1),
                             category=["movable_object.barrier" if c == AGENT_OTHER else "vehicle.car"
                                       for c in batch["agent_cls"][b].tolist()], n_agents=A)
    e = batch["ego_fut_trajs"][b].double().numpy()
    ye = _headings(np.concatenate([np.array([HISTORY]), e]))
    pe = np.concatenate([np.zeros((1, 2)), e.cumsum(0)])
    route = pe + EGO_FORWARD_OFFSET * np.stack([np.cos(ye), np.sin(ye)], 1)  # the expert's box centres
    s = np.concatenate([[0.0], np.linalg.norm(np.diff(route, axis=0), axis=1).cumsum()])
    scene = SimpleNamespace(world=SimpleNamespace(drivable=shapely.box(*ROAD)), route=SimpleNamespace(xy=route, s=s),
                            expert=SimpleNamespace(s=s), movers=[])
    return SimpleNamespace(ego=ego, t0=0, t_end=6, tracks=tracks, scene=scene)


def _sim_scores(run) -> dict[str, float]:
    m = {"nc": no_collision_score(collisions(run)), "dac": float(drivable_inside(run).all()), "ep": progress(run)[0],
         "ttc": float(not ttc_violations(run).any()), "comfort": comfort(run, dt=STEP)[0]}
    return {**m, "pdms": pdm_score(m)}


def test_pdm_reward_equals_the_sims_metrics_on_the_same_trajectories():
    """Every case against both samples: the reward's sub-scores and PDMS are the sim's, and the
    cases score what they were built for (so the agreement is not between two constant scores)."""
    batch, plans = _batch(), _plans()
    traj = torch.tensor(list(plans.values()))[None].expand(3, -1, -1, -1).contiguous()  # [3, M, 6, 2]
    got = pdm_subscores(traj, batch, RewardConfig(kind="pdm"))
    for b in range(3):
        for m, name in enumerate(plans):
            want = _sim_scores(_sim_run(np.array(plans[name]), batch, b))
            have = {k: float(v[b, m]) for k, v in got.items()}
            assert have == pytest.approx(want, abs=1e-5), (b, name)
    table = {name: tuple(round(float(got[k][1, m]), 4) for k in ("nc", "dac", "ep", "ttc", "comfort", "pdms"))
             for m, name in enumerate(plans)}
    assert table["straight"] == (1.0, 1.0, 1.0, 0.0, 1.0, round(7 / 12, 4))  # TTC behind the stopped car
    rear_end = collisions(_sim_run(np.array(plans["straight"]), batch, 1))  # hit from behind: not at fault
    assert [(c["from_behind"], c["at_fault"]) for c in rear_end] == [(True, False)]
    assert tuple(float(got[k][0, 0]) for k in ("nc", "pdms")) == (1.0, 1.0)  # no agents: a clean drive
    assert table["ram"][0] == 0.0 and table["ram"][5] == 0.0  # at-fault collision with the car ahead
    assert table["offroad"][:2] == (0.5, 0.0)  # the barrier (static: half) and off the road
    assert table["lane_change"][0] == 0.0  # into the oncoming car
    assert table["stop"] == (1.0, 1.0, 0.0, 1.0, 0.0, round(5 / 12, 4))  # no progress, -10 m/s^2 at once
    assert table["brake"][4] == 0.0 and 0.0 < table["brake"][2] < 1.0  # harsh, and some progress
    assert (table["curve"][4], table["sharp_curve"][4]) == (1.0, 0.0)
    assert got["ep"][2].tolist() == [1.0] * len(plans)  # the expert stays put: no progress to match


def test_pdm_reward_is_the_score_spread_over_the_logged_steps():
    """``r_t = pdms * mask_t / sum(mask)``: the return is the PDMS; unlogged steps get nothing."""
    batch, plans = _batch(), _plans()
    batch["ego_fut_masks"][1, 4:] = 0.0
    traj = torch.tensor(list(plans.values()))[None].expand(3, -1, -1, -1).contiguous()
    out = compute_rewards(traj, batch, RewardConfig(kind="pdm"))
    pdms = pdm_subscores(traj, batch, RewardConfig(kind="pdm"))["pdms"]
    torch.testing.assert_close(out["reward"].sum(-1), pdms)
    assert (out["reward"][1, :, 4:] == 0).all() and torch.allclose(out["reward"][1, :, 0], pdms[1] / 4)
    assert out["reward"].shape == out["nc"].shape == (3, len(plans), 6)
    assert pdms.unique().numel() >= 4  # the cases differ


def test_reward_kind_is_checked():
    with pytest.raises(Exception, match="model.reward.kind"):
        RewardConfig(kind="pdms")


def test_one_step_of_coirl_yaml_with_the_pdm_reward(tiny_world, tmp_path, monkeypatch):
    """``--model.reward.kind pdm`` on configs/coirl.yaml: one step with finite losses, per-step rewards
    that sum to the PDMS in [0, 1] and differ from the default reward's (the config's own terms,
    ``kind: product``) on the same samples."""
    import dataclasses

    import coirl.objective
    from coirl.cli import run as main
    from tests.conftest import cli_args

    seen: list[tuple] = []
    real = coirl.objective.compute_rewards

    def spy(traj, batch, cfg):
        out = real(traj, batch, cfg)
        seen.append((traj.detach().clone(), batch, cfg, out))
        return out

    monkeypatch.setattr(coirl.objective, "compute_rewards", spy)
    extra = ("--trainer.default_root_dir", str(tmp_path), "--test_after_fit", "false", "--model.reward.kind", "pdm")
    cli = main(["fit", *cli_args(tiny_world, "configs/coirl.yaml", extra=extra)])
    assert cli.trainer.global_step == 1 and cli.model.reward_cfg.kind == "pdm"
    metrics = {k: float(v) for k, v in cli.trainer.callback_metrics.items()}
    losses = {k: v for k, v in metrics.items() if k.startswith("train/loss")}
    assert "train/loss_act" in losses and all(math.isfinite(v) for v in losses.values()), losses
    assert "train/rl/reward_pdms" in metrics
    traj, batch, cfg, out = seen[0]
    returns = out["reward"].sum(-1)  # [B, K G]
    torch.testing.assert_close(returns, out["pdms"][..., 0])
    assert 0.0 <= float(returns.min()) and float(returns.max()) <= 1.0 and float(returns.std()) > 0
    default = compute_rewards(traj, batch, dataclasses.replace(cfg, kind="product"))["reward"]
    assert "pdms" not in compute_rewards(traj, batch, dataclasses.replace(cfg, kind="product"))
    assert (default - out["reward"]).abs().max() > 1e-2
