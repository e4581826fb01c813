"""The RL side's instruments and switches (issue 24): what reaches the actor, measured on tiny
batches, and each switch changing what it claims."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coirl.rewards import RewardConfig, compute_rewards
from coirl.rl import instruments
from coirl.rl.advantages import group_zscore
from tests.batch_factory import make_batch
from tests.test_fidelity import _colliding_batch
from tests.test_module import tiny_module


def test_critic_signal_measures_what_the_z_score_keeps():
    returns = torch.tensor([[[1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0]]])  # [B=1, K=2, G=4]
    v_next = torch.tensor([[[5.0, 5.0, 5.0, 5.0], [0.0, 2.0, 0.0, 2.0]]])
    out = instruments.critic_signal(returns, v_next, 0.5, group_zscore(returns))
    assert out["vref_std_step1"].item() == 0.0 and out["vref_std_step2"].item() == pytest.approx(0.5)
    assert out["return_std_step1"].item() == pytest.approx(torch.tensor([1.0, 2, 3, 4]).std(unbiased=False).item())
    assert out["return_std_step2"].item() == 0.0
    assert out["adv_corr_pggs"].item() == pytest.approx(1.0, abs=1e-5)  # the same advantage: only group 1 varies
    anti = instruments.critic_signal(returns, v_next, 0.5, -returns)
    assert anti["adv_corr_pggs"].item() == pytest.approx(-1.0, abs=1e-5)
    naive = instruments.critic_signal(returns[:, :1], v_next[:, :1], 0.5, returns[:, :1])
    assert set(naive) == {"vref_std_all", "return_std_all", "adv_corr_pggs"}


def test_collision_signal_and_sigma_floor():
    col = torch.ones(2, 3, 4, 6)  # [B, K, G, n]
    col[0, 0, 1, 5] = 0.0  # group (0, 0): one of four samples collides at its last step
    col[1, 2, :, 0] = 0.0  # group (1, 2): all collide: no signal
    out = instruments.collision_signal(col)
    assert [out[f"collision_signal_step{i}"].item() for i in (1, 2, 3)] == [0.5, 0.0, 0.0]
    sigma = torch.tensor([[0.2, 0.2000001, 0.5, 1.0]])
    assert instruments.sigma_floor(sigma, 0.2)["sigma_floor_share"].item() == 0.5


def test_world_model_error_reads_without_drawing_random_numbers():
    m = tiny_module(dropout=0.1).train()
    b = make_batch()
    cur = m.planner.perceive_all(b["img"], b["lidar2img"], b["ego_fut_cmd"])
    prev = m.planner.perceive_all(b["img_prev"], b["lidar2img_prev"], b["ego_fut_cmd_prev"])
    state = torch.get_rng_state()
    err = instruments.world_model_error(m.world_model, prev["rl"], cur["rl"])
    assert torch.equal(torch.get_rng_state(), state) and m.world_model.training
    m.world_model.eval()
    with torch.no_grad():
        want = ((m.world_model(prev["rl"]["tokens"], prev["rl"]["mu"]) - cur["rl"]["tokens"]) ** 2).mean()
    assert err.item() == pytest.approx(want.item())


def _corr_numpy(returns: torch.Tensor, advantage: torch.Tensor) -> float:
    """The mean over groups ``[B, K, G]`` where both vary of numpy's Pearson correlation."""
    r, a = returns.double().numpy(), advantage.double().numpy()
    corrs = [np.corrcoef(r[b, k], a[b, k])[0, 1] for b in range(r.shape[0]) for k in range(r.shape[1])
             if r[b, k].std(ddof=1) > 1e-6 and a[b, k].std(ddof=1) > 1e-6]
    assert corrs, "no group varies: the correlation is undefined"
    return float(np.mean(corrs))


def test_critic_signal_correlation_is_pearsons():
    g = torch.Generator().manual_seed(0)
    returns = torch.rand(2, 3, 8, generator=g)
    advantage = 0.7 * returns + 0.3 * torch.rand(2, 3, 8, generator=g)  # correlated, not exactly
    returns[1, 2] = 0.5  # a group without spread is left out
    want = _corr_numpy(returns, advantage)
    assert 0.5 < want < 0.99
    got = instruments.critic_signal(returns, torch.zeros_like(returns), 0.5, advantage)["adv_corr_pggs"]
    assert got.item() == pytest.approx(want, abs=1e-5)


INSTRUMENTS = (*(f"vref_std_step{i}" for i in range(1, 7)), *(f"return_std_step{i}" for i in range(1, 7)),
               "adv_corr_pggs", *(f"collision_signal_step{i}" for i in range(1, 7)), "sigma_floor_share",
               "wm_error_il", "wm_error_rl")


def test_the_instruments_are_in_the_iterations_diagnostics(monkeypatch):
    """Every instrument is in the iteration's diagnostics, finite, and equal to a value computed
    here: the correlation with numpy on the advantages and returns the critic's instrument was
    given, the collision signal by counting the rollout's groups, the sigma floor share on a batch
    built so that 3 samples of 4 sit at the floor.

    The batch: every expert drives 3 m per step and so does the RL actor's anchor, so that every
    group's returns vary well above the z-score's eps (1e-6; groups whose return std is within
    a few eps have their correlation shrunk towards 0, so there the instrument is not Pearson's);
    the reference critic is scaled so that gamma V_ref(s'_hat) varies as much as the returns
    (the correlation is then about 0.4, not 1); a car 2 m right of sample 3's path at 6 m ahead."""
    from coirl import objective

    seen: dict[str, torch.Tensor] = {}
    critic_signal, compute = instruments.critic_signal, objective.compute_rewards

    def spy_critic(returns, v_ref_next, gamma, advantage):
        seen["returns"], seen["advantage"] = returns.detach().clone(), advantage.detach().clone()
        return critic_signal(returns, v_ref_next, gamma, advantage)

    def spy_rewards(traj, batch, cfg=None):
        out = compute(traj, batch, cfg)
        seen["collision"] = out["collision"].detach().clone()  # [B, K x G, n]
        return out

    monkeypatch.setattr(instruments, "critic_signal", spy_critic)
    monkeypatch.setattr(objective, "compute_rewards", spy_rewards)
    m = tiny_module()
    b = make_batch(B=4)
    b["ego_fut_cmd"] = torch.nn.functional.one_hot(torch.tensor([0, 0, 0, 2]), 3).float()
    b["ego_fut_trajs"][:] = torch.tensor([0.0, 3.0])
    b["agent_fut_boxes"][3, 0] = torch.tensor([2.0, 6.0, 4.5, 1.9, math.pi / 2])  # beside sample 3's path
    with torch.no_grad():  # the RL sigma: command 0 far below the floor (0.2), command 2 at softplus(1) = 1.31
        m.actors["rl"].anchor[..., 1] = 3.0
        m.reference_critic.value_head[-1].weight.mul_(5000.0)
        head = m.actors["rl"].stochastic_head[-1]
        head.weight.zero_()
        head.bias.copy_(torch.tensor([-20.0, 0.0, 1.0]))
    torch.manual_seed(0)
    _, diag, _ = m.losses(b, 0)
    missing = [k for k in INSTRUMENTS if k not in diag]
    assert not missing, f"instruments missing from the diagnostics: {missing}"
    assert all(torch.isfinite(diag[k]) for k in INSTRUMENTS), {k: diag[k].item() for k in INSTRUMENTS}
    assert diag["sigma_floor_share"].item() == 0.75  # 18 of the 24 (sample, step) sigmas
    assert seen["returns"].std(-1).min() > 1e-3  # every group varies: the correlation is Pearson's
    corr = _corr_numpy(seen["returns"], seen["advantage"])
    assert 0.2 < corr < 0.8 and diag["adv_corr_pggs"].item() == pytest.approx(corr, abs=1e-4)
    assert diag["advantage_abs"].item() == pytest.approx(seen["advantage"].abs().mean().item())  # the actor's advantage
    collided = (seen["collision"].reshape(4, 6, -1, 6) < 1.0).any(-1)  # [B, K, G]: the sample collides at some step
    G = collided.shape[-1]
    counts = [sum(0 < int(collided[s, k].sum()) < G for s in range(4)) for k in range(6)]  # mixed groups per step
    assert [diag[f"collision_signal_step{k + 1}"].item() for k in range(6)] == [c / 4 for c in counts]
    assert any(counts) and not all(counts)  # the constructed car makes some groups mixed, not all
    assert diag["wm_error_il"].item() > 0 and diag["wm_error_rl"].item() > 0


@pytest.mark.parametrize("method", ["adcgs", "pggs", "cql"])
def test_the_actor_term_follows_the_advantage_computed_here(method):
    """L_act = -mean(A log pi) with A computed here from the rollout: the z-scored returns (PGGS),
    R + gamma V_ref(WM(s, a)) - V(s) (ADCGS) or Q(s, a) (CQL). Catches a flipped advantage
    anywhere between the advantage and the actor loss: before this test, negating the advantage
    handed to the ADCGS, PGGS or CQL actor loss in coirl/objective.py passed every RL test."""
    from coirl import objective

    m = tiny_module(rl_method=method)
    b = make_batch()
    cur = m.planner.perceive_all(b["img"], b["lidar2img"], b["ego_fut_cmd"])["rl"]
    torch.manual_seed(3)
    ro, _, _ = objective.rollout(m.planner, m.nets, b, cur, m.reward_cfg, m.hparams)
    terms, _, advantage = objective.RL_METHODS[method](m.nets, ro, b, m.reward_cfg, m.hparams)
    B, K, G = ro.returns.shape
    with torch.no_grad():
        if method == "pggs":
            value = ro.returns
        elif method == "adcgs":
            s = ro.state
            v_next = m.nets.reference_critic(m.nets.world_model(s[:, None, None].expand(B, K, G, *s.shape[1:]), ro.actions))
            value = ro.returns + m.hparams["gamma"] * v_next - m.nets.critic(s)[:, None, None]
        else:
            value = objective.q_value(m.nets, ro.state, ro.actions.flatten(1, 2)).reshape(B, K, G)
    want = (value - value.mean(-1, keepdim=True)) / (value.std(-1, unbiased=False, keepdim=True) + 1e-6)
    torch.testing.assert_close(advantage, want, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(terms["act"], -(want * ro.logp).mean(), atol=1e-5, rtol=1e-4)


def test_sigma_offset_keeps_a_gradient_at_the_floor():
    grads = {}
    for bound in ("clamp", "offset"):
        m = tiny_module(sigma_bound=bound)
        actor = m.actors["rl"]
        with torch.no_grad():
            actor.stochastic_head[-1].bias.fill_(-20.0)  # softplus(raw) ~ 0: far below the floor
            actor.stochastic_head[-1].weight.zero_()
        wp = torch.randn(2, 6, 16)
        sigma = actor.heads(wp, torch.eye(3)[[2, 2]])["sigma"]
        assert sigma.min().item() == pytest.approx(0.2, abs=1e-6)
        sigma.sum().backward()
        grads[bound] = actor.stochastic_head[-1].bias.grad.abs().sum().item()
    assert grads["clamp"] == 0.0 and grads["offset"] > 0.0
    with pytest.raises(ValueError, match="sigma_bound"):
        tiny_module(sigma_bound="exp")


def test_collision_penalty_does_not_fade_with_the_horizon():
    b, plan = _colliding_batch()
    b["agent_fut_boxes"][..., 1] = 12.0  # the parked car 12 m ahead: the expert (0.5 m per step) never reaches it
    late = plan.clone()
    late[..., :3, 1] = 0.5  # the expert's pace for 3 steps, then 3 m per step: reaches the car at step 5
    late[..., 3:, 1] = 3.0
    for traj in (plan, late):
        mult = compute_rewards(traj, b, RewardConfig(map=False))
        pen = compute_rewards(traj, b, RewardConfig(map=False, collision_mode="penalty", collision_penalty=1.0))
        hit = mult["collision"] < 1
        assert hit.any()
        # multiply: a collided step's reward is 0, what the imitation factor was worth there
        assert (mult["reward"][hit] == 0).all()
        # penalty: imitation - 1 at every collided step, whatever the imitation factor
        torch.testing.assert_close(pen["reward"][hit], mult["imitation"][hit] - 1.0)
        torch.testing.assert_close(pen["reward"][~hit], mult["reward"][~hit])


def _grads(m, loss) -> dict[str, bool]:
    m.zero_grad(set_to_none=True)
    loss.backward(retain_graph=True)
    touched = lambda mod: any(p.grad is not None and p.grad.abs().sum() > 0 for p in mod.parameters())  # noqa: E731
    return {"wm": touched(m.world_model), "rl": touched(m.actors["rl"]), "il": touched(m.actors["il"]),
            "critic": touched(m.critic)}


def test_world_model_on_rl_tokens_trains_the_world_model_only():
    m = tiny_module(wm_on_rl=True)
    parts, _, _ = m.losses(make_batch(), 0)
    assert list(parts)[:4] == ["imi", "wm", "imi_prev", "wm_rl"] and parts["wm_rl"].item() > 0
    assert _grads(m, parts["wm_rl"]) == {"wm": True, "rl": False, "il": False, "critic": False}
    assert "wm_rl" not in tiny_module().losses(make_batch(), 0)[0]


def test_critic_on_imagined_states_adds_a_critic_term():
    b = make_batch()
    off, on = tiny_module(), tiny_module(critic_on_imagined=True)
    torch.manual_seed(0)
    p_off, _, _ = off.losses(b, 0)
    torch.manual_seed(0)
    p_on, _, _ = on.losses(b, 0)
    assert p_on["cri"].item() > p_off["cri"].item()  # the imagined state's error is added
    assert _grads(on, p_on["cri"]) == {"wm": False, "rl": False, "il": False, "critic": True}
    torch.testing.assert_close(p_on["act"], p_off["act"])  # the actor's advantage is unchanged


def test_exchanging_the_decision_path_leaves_two_identical_planners():
    from coirl.callbacks import Competition
    from coirl.callbacks.competition import exchange

    b = make_batch()
    for kind, same in (("release", False), ("decision_path", True)):
        m = tiny_module(il_mask="inverse", rl_mask="inverse").eval()
        comp = Competition(exchange=kind)
        comp.setup(None, m, "fit")
        assert ("waypoint_attn" in comp.modules) == same
        exchange(m.actors["il"], m.actors["rl"], comp.modules, "replace", 0.5)
        with torch.no_grad():
            plans = m.planner.plan_batch(b)
        assert torch.equal(plans["il"], plans["rl"]) == same


def test_advantage_correlation_is_pearsons_also_for_small_spreads():
    """Groups whose returns vary by about 1e-5 still give Pearson's correlation (the z-score's
    eps of 1e-6 once pulled such a group's value towards 0: -0.83 for an exact -1)."""
    from coirl.rl.instruments import critic_signal

    g = torch.Generator().manual_seed(0)
    returns = 1.0 + 1e-5 * torch.randn(3, 1, 8, generator=g, dtype=torch.float64)
    advantage = -2.0 * returns + 0.5  # perfectly anti-correlated in every group
    out = critic_signal(returns, torch.zeros_like(returns), 0.5, advantage)
    assert float(out["adv_corr_pggs"]) == pytest.approx(-1.0, abs=1e-9)
