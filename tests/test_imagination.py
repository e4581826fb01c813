"""Multi-step imagination (issue 31 item 1, ``model.imagination_horizon``): the one loop over the
world model, the executed trajectory, the gamma^H bootstrap, H = 1 equal to the one-step code,
the clear errors, and the world model's error along a chain."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from coirl import objective
from coirl.config import UserError
from coirl.rewards import compute_rewards
from coirl.rl import advantages, imagination, instruments
from coirl.rl import losses as L
from coirl.rl.sampling import gaussian_log_prob, step_aware_sample
from tests.batch_factory import make_batch
from tests.test_module import tiny_module


class _Shift(nn.Module):
    """A toy world model: every token moves by the plan's summed displacement, ``[*, N, D]``."""

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return s + a.sum(dim=(-2, -1))[..., None, None]


def test_imagine_is_the_loop_s_next_equals_wm_of_s_and_plan():
    s0 = torch.arange(6.0).reshape(1, 2, 3)  # [B=1, N=2, D=3]
    plans = torch.tensor([[[[1.0, 0.0]], [[0.0, 2.0]], [[0.5, 0.5]]]])  # [B, H=3, n=1, 2]
    states, taus = imagination.imagine(_Shift(), s0, plans)
    assert states.shape == (1, 4, 2, 3) and torch.equal(taus, plans)
    for k, shift in enumerate([0.0, 1.0, 3.0, 4.0]):  # cumulative sums of the plans' totals 1, 2, 1
        assert torch.equal(states[:, k], s0 + shift)
    seen = []
    states_cb, _ = imagination.imagine(_Shift(), s0, lambda k, s: (seen.append(s.clone()), plans[:, k])[1], 3)
    assert torch.equal(states_cb, states) and all(torch.equal(a, states[:, k]) for k, a in enumerate(seen))


def test_executed_trajectory_takes_each_plans_first_step_in_the_first_frame():
    plans = torch.zeros(2, 6, 2)  # H = 2, n = 6
    plans[0, :, 1] = 1.0  # plan 0: straight ahead (+y), 1 m a step
    plans[1, :, 1] = 2.0  # plan 1 in its own frame: straight ahead, 2 m a step
    executed, scored = imagination.executed_trajectory(plans)
    assert executed.shape == (2, 2) and scored.shape == (6, 2)
    assert torch.equal(executed[0], plans[0, 0])  # the first step is the first plan's first step
    torch.testing.assert_close(scored, torch.cat([plans[0, :1], plans[1, :5]]))  # heading unchanged
    turned = plans.clone()
    turned[0, 0] = torch.tensor([1.0, 0.0])  # step 0 turns right: frame 1's forward is frame 0's +x
    _, scored = imagination.executed_trajectory(turned)
    torch.testing.assert_close(scored[1:], torch.tensor([[2.0, 0.0]]).expand(5, 2), atol=1e-6, rtol=0)
    one = imagination.executed_trajectory(plans[:1])[1]
    assert torch.equal(one, plans[0])  # H = 1: the plan itself
    with pytest.raises(ValueError, match="logged horizon"):
        imagination.executed_trajectory(torch.zeros(7, 6, 2))


class _Const(nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.full(s.shape[:-2], self.value)


class _FirstEntry(nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return s[..., 0, 0]


class _NoCall(nn.Module):
    def forward(self, *args):
        raise AssertionError("the world model must not be called when the chain's end state is given")


def test_h2_bootstraps_gamma_squared_v_ref_of_the_chains_end_state():
    """R = [1, 0, 0], V_ref(s_H) = [0, 8, 4], gamma = 0.5, H = 2, V(s) = 0.3: target R + 0.25 V_ref
    = [1, 2, 1], a_long = [0.7, 1.7, 0.7], z-score [-1/sqrt2, sqrt2, -1/sqrt2]; L_cri = mean (0.3 -
    target)^2 = 1.29."""
    B, K, G, N, D, n = 1, 1, 3, 2, 2, 6
    end = torch.zeros(B, K, G, N, D)
    end[0, 0, :, 0, 0] = torch.tensor([0.0, 8.0, 4.0])
    returns = torch.tensor([[[1.0, 0.0, 0.0]]])
    ro = objective.Rollout(actions=torch.zeros(B, K, G, n, 2), logp=torch.zeros(B, K, G),
                           logp_steps=torch.zeros(B, K, G, n),
                           logp_old=None, rewards=torch.zeros(B, K, G, n), returns=returns, state=torch.zeros(B, N, D),
                           plans=torch.zeros(B, K, G, 2, n, 2), end_state=end, horizon=2)
    nets = objective.Nets(world_model=_NoCall(), critic=_Const(0.3), reference_critic=_FirstEntry())
    hp = {"gamma": 0.5, "critic_weight": 1.0, "pg_estimator": "score_function"}
    adv, cri, _ = objective.dreaming_critic(nets, ro, hp)
    r2 = math.sqrt(2.0)
    torch.testing.assert_close(adv, torch.tensor([[[-1 / r2, r2, -1 / r2]]]), atol=1e-5, rtol=0)
    assert cri.item() == pytest.approx((0.49 + 2.89 + 0.49) / 3, abs=1e-6)


@pytest.mark.parametrize("method", ["adcgs", "pggs"])
def test_h1_rl_losses_equal_the_one_step_formula(method):
    """With imagination_horizon 1 the RL losses through the new code are, bit for bit, today's
    one-step arithmetic written out here: sampler, rewards of the plan, gamma V_ref(WM(s, a))."""
    m = tiny_module(rl_method=method, imagination_horizon=1)
    b = make_batch()
    cur = m.planner.perceive_all(b["img"], b["lidar2img"], b["ego_fut_cmd"])["rl"]
    hp = {**m.hparams, "critic_on_imagined": False}
    torch.manual_seed(5)
    parts, _ = objective.rl_objective(m.planner, m.nets, b, cur, None, m.reward_cfg, hp, m.actors["rl"])
    torch.manual_seed(5)
    s = step_aware_sample(cur["mu"], cur["sigma"], hp["group_size"])
    B, K, G, n, _ = s["actions"].shape
    rewards = compute_rewards(s["actions"].reshape(B, K * G, n, 2), b, m.reward_cfg)["reward"]
    returns = rewards.reshape(B, K, G, n).sum(-1)
    state = cur["tokens"].detach()
    if method == "adcgs":
        v_s = m.nets.critic(state)
        with torch.no_grad():
            v_next = m.nets.reference_critic(m.nets.world_model(state[:, None, None].expand(B, K, G, *state.shape[1:]),
                                                                s["actions"]))
        a = advantages.adcgs(returns, v_s.detach(), v_next, hp["gamma"])
        assert torch.equal(parts["cri"], hp["critic_weight"] * L.critic_loss(v_s, a["target"]))
        adv = a["advantage"]
    else:
        adv = advantages.pggs(returns)["advantage"]
    assert torch.equal(parts["act"], hp["rl_weight"] * L.actor_loss(s["logp"], adv))


def test_h2_chains_replan_at_the_imagined_state_and_score_the_executed_steps():
    m = tiny_module(imagination_horizon=2)
    b = make_batch()
    cur = m.planner.perceive_all(b["img"], b["lidar2img"], b["ego_fut_cmd"])["rl"]
    torch.manual_seed(7)
    ro, rewards, _ = objective.rollout(m.planner, m.nets, b, cur, m.reward_cfg, m.hparams, m.actors["rl"])
    torch.manual_seed(7)
    s = step_aware_sample(cur["mu"], cur["sigma"], m.hparams["group_size"])
    B, K, G, n, _ = s["actions"].shape
    assert ro.plans.shape == (B, K, G, 2, n, 2) and ro.actions.shape == (B, K, G, n, 2) and ro.horizon == 2
    assert torch.equal(ro.plans[..., 0, :, :], s["actions"])  # plan 0 is the sampler's draw at s_0
    assert torch.equal(ro.actions[..., 0, :], s["actions"][..., 0, :])  # the first executed step: plan 0's first
    with torch.no_grad():  # s_1 = WM(s_0, plan 0); s_2 = WM(s_1, plan 1)
        s0 = cur["tokens"][:, None, None].expand(B, K, G, *cur["tokens"].shape[1:])
        s1 = m.world_model(s0, ro.plans[..., 0, :, :])
        torch.testing.assert_close(ro.end_state, m.world_model(s1, ro.plans[..., 1, :, :]))
    out = m.actors["rl"].plan(s1.reshape(B * K * G, *s1.shape[-2:]), b["ego_fut_cmd"].repeat_interleave(K * G, 0))
    mu1, sigma1 = out["mu"].reshape(B, K, G, n, 2), out["sigma"].reshape(B, K, G, n)
    logp1 = gaussian_log_prob(ro.plans[..., 1, :, :], mu1, sigma1)
    torch.testing.assert_close(ro.logp, s["logp"] + logp1.sum(-1))  # log pi of both plans
    moved = (ro.plans[..., 1, :, :] - mu1.detach()).abs().amax(-1) > 0  # [B, K, G, n]
    assert torch.equal(moved, torch.eye(n, dtype=torch.bool)[None, :, None].expand(B, K, G, n))  # step-aware at s_1 too
    scored = imagination.executed_trajectory(ro.plans)[1]
    want = compute_rewards(scored.reshape(B, K * G, n, 2), b, m.reward_cfg)["reward"].reshape(B, K, G, n)
    assert torch.equal(ro.actions, scored) and torch.equal(rewards, want)
    ro.logp.sum().backward()  # log pi of the imagined state's plan trains the actor
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.actors["rl"].planning_head.parameters())


@pytest.mark.parametrize("kw, match", [
    (dict(imagination_horizon=2, rl_method="cql"), "rl_method"),
    (dict(imagination_horizon=2, rl_method="ppo_lite"), "rl_method"),
    (dict(imagination_horizon=2, pg_estimator="release"), "pg_estimator"),
    (dict(imagination_horizon=7), "1 .. n_steps"),
])
def test_unsupported_horizons_raise_a_user_error_naming_the_option(kw, match):
    m = tiny_module(**kw)
    with pytest.raises(UserError, match=f"imagination_horizon.*{match}|{match}.*imagination_horizon"):
        m.losses(make_batch(), 0)


def test_world_model_drift_on_the_il_chain():
    m = tiny_module(dropout=0.1).train()
    b = make_batch()
    cur = m.planner.perceive_all(b["img"], b["lidar2img"], b["ego_fut_cmd"])["il"]
    prev = m.planner.perceive_all(b["img_prev"], b["lidar2img_prev"], b["ego_fut_cmd_prev"])["il"]
    rng = torch.get_rng_state()
    out = instruments.world_model_drift(m.world_model, m.actors["il"], prev, cur, b["ego_fut_cmd"], 3)
    assert torch.equal(torch.get_rng_state(), rng) and m.world_model.training and m.actors["il"].training
    assert set(out) == {"wm_chain_error_step1", "wm_chain_copy_error", "wm_chain_gap_step2", "wm_chain_gap_step3"}
    assert out["wm_chain_error_step1"].item() == pytest.approx(
        instruments.world_model_error(m.world_model, prev, cur).item())
    m.eval()
    with torch.no_grad():
        wm, plan = m.world_model, lambda s: m.actors["il"].plan(s, b["ego_fut_cmd"])["mu"]
        a1 = wm(prev["tokens"], prev["mu"])
        a2, b1 = wm(a1, plan(a1)), wm(cur["tokens"], plan(cur["tokens"]))
        a3, b2 = wm(a2, plan(a2)), wm(b1, plan(b1))
    assert out["wm_chain_gap_step2"].item() == pytest.approx(((a2 - b1) ** 2).mean().item(), rel=1e-5)
    assert out["wm_chain_gap_step3"].item() == pytest.approx(((a3 - b2) ** 2).mean().item(), rel=1e-5)
    assert out["wm_chain_copy_error"].item() == pytest.approx(((prev["tokens"] - cur["tokens"]) ** 2).mean().item())


def test_demo_plus_trains_one_step_with_imagination_horizon_2(tiny_world, tmp_path):
    """The option through the CLI on the combination row: one step, the chain's instruments logged."""
    from coirl.cli import run
    from tests.conftest import cli_args

    extra = ("--trainer.default_root_dir", str(tmp_path), "--test_after_fit", "false",
             "--model.imagination_horizon", "2", "--model.group_size", "4", "--diagnostics.every_n_steps", "1")
    cli = run(["fit", *cli_args(tiny_world, "configs/demo_plus.yaml", extra=extra)])
    assert cli.trainer.global_step == 1 and cli.model.hparams.imagination_horizon == 2
    metrics = cli.trainer.callback_metrics
    assert torch.isfinite(metrics["train/loss_act"]) and float(metrics["train/loss_cri"]) > 0
    assert float(metrics["train/rl/wm_chain_gap_step2"]) >= 0  # the chain's instrument is logged
    assert float(metrics["train/rl/wm_chain_error_step1"]) == pytest.approx(float(metrics["train/rl/wm_error_il"]))
    assert all(torch.isfinite(p).all() for p in cli.model.parameters())


def test_wm_residual_reaches_the_world_model_and_one_step_trains_its_change(tiny_world, tmp_path):
    """``--model.wm_residual true`` through the CLI on the combination row at H = 2: the world
    model predicts ``s + W x`` with ``W`` zero at the start and moved by the one step (L_wm reaches
    it); the chain's instruments are logged and finite."""
    from coirl.cli import run
    from tests.conftest import cli_args

    extra = ("--trainer.default_root_dir", str(tmp_path), "--test_after_fit", "false", "--model.wm_residual", "true",
             "--model.imagination_horizon", "2", "--model.group_size", "4", "--diagnostics.every_n_steps", "1")
    cli = run(["fit", *cli_args(tiny_world, "configs/demo_plus.yaml", extra=extra)])
    change = cli.model.world_model.change
    assert cli.trainer.global_step == 1 and cli.model.hparams.wm_residual is True and change is not None
    assert change.weight.abs().max().item() > 0  # zero before the step
    metrics = cli.trainer.callback_metrics
    assert torch.isfinite(metrics["train/rl/wm_chain_gap_step2"]) and torch.isfinite(metrics["train/loss_wm"])
