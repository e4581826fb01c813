"""Tests of coirl.rl: sampling, advantages, losses (values checked by hand)."""

from __future__ import annotations

import math

import pytest
import torch

from coirl.rl import (
    actor_loss,
    adcgs,
    bc_nll,
    cql_penalty,
    critic_loss,
    gaussian_log_prob,
    group_zscore,
    imitation_l1,
    naive_sample,
    pggs,
    ppo_lite_loss,
    step_aware_sample,
    world_model_mse,
)
from coirl.rl.sampling import release_log_prob

LOG2PI = math.log(2 * math.pi)


def _policy(b: int = 2, n: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(b, n, 2, generator=g).requires_grad_()
    sigma = (0.2 + torch.rand(b, n, generator=g)).requires_grad_()
    return mu, sigma


def test_gaussian_log_prob_matches_torch_normal() -> None:
    mu, sigma = _policy()
    a = torch.randn(2, 6, 2)
    ref = torch.distributions.Normal(mu, sigma[..., None]).log_prob(a).sum(-1)
    torch.testing.assert_close(gaussian_log_prob(a, mu, sigma), ref)
    # hand value: a = mu, sigma = 1 -> -log(2 pi)
    z = torch.zeros(1, 1, 2)
    assert gaussian_log_prob(z, z, torch.ones(1, 1)).item() == pytest.approx(-LOG2PI)


def test_step_aware_sample_is_mean_except_its_step() -> None:
    mu, sigma = _policy()
    out = step_aware_sample(mu, sigma, 8, generator=torch.Generator().manual_seed(3))
    acts = out["actions"]
    assert acts.shape == (2, 6, 8, 6, 2)
    assert out["logp"].shape == (2, 6, 8)
    assert torch.equal(out["step"], torch.arange(6))
    assert not acts.requires_grad
    mu_b = mu.detach()[:, None, None].expand_as(acts)
    same = (acts == mu_b).all(-1)  # [B, i, G, t]
    eye = torch.eye(6, dtype=torch.bool)[None, :, None, :].expand_as(same)
    assert same[~eye].all()  # exactly the mean away from the sampled step
    assert not same[eye].any()  # the sampled step always moved
    # logp is the sum over all steps of log pi_t at the (detached) actions
    ref = gaussian_log_prob(acts, mu[:, None, None], sigma[:, None, None]).sum(-1)
    torch.testing.assert_close(out["logp"], ref)


def test_step_aware_sample_statistics_and_determinism() -> None:
    mu = torch.zeros(1, 3, 2)
    sigma = torch.tensor([[0.5, 1.0, 2.0]])
    out = step_aware_sample(mu, sigma, 4000, generator=torch.Generator().manual_seed(0))
    for i in range(3):
        z = out["actions"][0, i, :, i] / sigma[0, i]
        assert z.std().item() == pytest.approx(1.0, abs=0.05)
        assert z.mean().abs().item() < 0.05
    again = step_aware_sample(mu, sigma, 4000, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out["actions"], again["actions"])


def test_naive_sample_moves_every_step() -> None:
    mu, sigma = _policy()
    out = naive_sample(mu, sigma, 8, generator=torch.Generator().manual_seed(1))
    assert out["actions"].shape == (2, 1, 8, 6, 2)
    assert out["logp"].shape == (2, 1, 8)
    moved = (out["actions"] != mu.detach()[:, None, None]).all(-1)
    assert moved.all()
    ref = gaussian_log_prob(out["actions"], mu[:, None, None], sigma[:, None, None]).sum(-1)
    torch.testing.assert_close(out["logp"], ref)


@pytest.mark.parametrize("sampler", [step_aware_sample, naive_sample])
def test_logp_gradients_reach_mu_and_sigma_not_actions(sampler) -> None:
    mu, sigma = _policy()
    out = sampler(mu, sigma, 4, generator=torch.Generator().manual_seed(2))
    assert out["actions"].grad_fn is None
    out["logp"].sum().backward()
    assert mu.grad is not None and mu.grad.abs().sum() > 0
    assert sigma.grad is not None and sigma.grad.abs().sum() > 0
    # hand gradient for naive sampling: d/dmu sum_g log N = sum_g (a - mu) / sigma^2
    if sampler is naive_sample:
        a = out["actions"][:, 0]  # [B, G, n, 2]
        expect = ((a - mu.detach()[:, None]) / sigma.detach()[:, None, :, None] ** 2).sum(1)
        torch.testing.assert_close(mu.grad, expect)


@pytest.mark.parametrize("sampler", [step_aware_sample, naive_sample])
def test_release_sampler_draws_the_same_actions_with_non_detached_arithmetic(sampler) -> None:
    mu, sigma = _policy()
    ours = sampler(mu, sigma, 8, generator=torch.Generator().manual_seed(4))
    rel = sampler(mu, sigma, 8, generator=torch.Generator().manual_seed(4), estimator="release")
    # same draws (mu + sqrt(sigma^2) eps through the Cholesky factor), detached for the rewards
    torch.testing.assert_close(rel["actions"], ours["actions"], atol=1e-6, rtol=0)
    assert rel["actions"].grad_fn is None
    # MultivariateNormal(mu, sigma^2 I).log_prob: the isotropic density up to rounding
    torch.testing.assert_close(rel["logp"], ours["logp"], atol=1e-4, rtol=1e-5)
    ref = release_log_prob(rel["actions"], mu[:, None, None], sigma[:, None, None])
    torch.testing.assert_close(ref, gaussian_log_prob(rel["actions"], mu[:, None, None], sigma[:, None, None]),
                               atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("sampler", [step_aware_sample, naive_sample])
def test_release_actor_gradient_is_zero_and_ours_is_not(sampler, dtype, tol) -> None:
    """The release's arithmetic: log pi at reparameterised samples from the non-detached
    mean, so (a - mu) / sigma = eps, and z-scored advantages cancel the -log sigma terms."""
    grads = {}
    for est in ("score_function", "release"):
        mu, sigma = (t.detach().to(dtype).requires_grad_() for t in _policy())
        out = sampler(mu, sigma, 32, generator=torch.Generator().manual_seed(5), estimator=est)
        returns = torch.randn(out["logp"].shape, generator=torch.Generator().manual_seed(6), dtype=dtype)
        actor_loss(out["logp"], group_zscore(returns, unbiased=est == "release")).backward()
        grads[est] = (mu.grad.abs().max().item(), sigma.grad.abs().max().item())
    assert min(grads["score_function"]) > 1e-3
    assert grads["release"][0] == 0.0  # mu: a - mu = mu + L eps - mu and the mean steps cancel exactly
    assert grads["release"][1] < tol  # sigma: only the group-constant -2 log sigma terms, times sum_g A_g = 0


def test_group_zscore_unbiased_is_the_release_std() -> None:
    x = torch.tensor([[1.0, 2.0, 4.0, 7.0]])
    torch.testing.assert_close(group_zscore(x, unbiased=True), (x - x.mean()) / (x.std() + 1e-6))
    torch.testing.assert_close(group_zscore(x, unbiased=True), group_zscore(x) * math.sqrt(3 / 4), rtol=1e-5, atol=0)
    with pytest.raises(ValueError, match="groups of >= 2"):
        group_zscore(torch.ones(2, 1), unbiased=True)


def test_sampling_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="sigma must be"):
        step_aware_sample(torch.zeros(2, 6, 2), torch.ones(2, 5), 4)
    with pytest.raises(ValueError, match="mu must be"):
        naive_sample(torch.zeros(6, 2), torch.ones(6), 4)
    with pytest.raises(ValueError, match="estimator 'exact'"):
        naive_sample(torch.zeros(2, 6, 2), torch.ones(2, 6), 4, estimator="exact")


def test_group_zscore() -> None:
    x = torch.randn(3, 6, 32) * 5 + 2
    z = group_zscore(x)
    torch.testing.assert_close(z.mean(-1), torch.zeros(3, 6), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.std(-1, unbiased=False), torch.ones(3, 6), atol=1e-4, rtol=0)
    assert torch.equal(group_zscore(torch.full((2, 4), 7.0)), torch.zeros(2, 4))
    torch.testing.assert_close(
        group_zscore(torch.tensor([1.0, 3.0])), torch.tensor([-1.0, 1.0]), atol=1e-5, rtol=0
    )


def test_adcgs_target_and_advantage() -> None:
    g = torch.Generator().manual_seed(0)
    returns = torch.rand(2, 6, 16, generator=g) * 6
    v_ref_next = torch.randn(2, 6, 16, generator=g)
    v_s = torch.tensor([0.3, -1.0])
    out = adcgs(returns, v_s, v_ref_next, gamma=0.5)
    torch.testing.assert_close(out["target"], returns + 0.5 * v_ref_next)
    torch.testing.assert_close(out["a_long"], returns + 0.5 * v_ref_next - v_s[:, None, None])
    torch.testing.assert_close(out["advantage"].mean(-1), torch.zeros(2, 6), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["advantage"].std(-1, unbiased=False), torch.ones(2, 6), atol=1e-4, rtol=0)
    # V(s) is constant within a group, so the z-scored advantage does not depend on it
    other = adcgs(returns, v_s + 10.0, v_ref_next, gamma=0.5)
    torch.testing.assert_close(other["advantage"], out["advantage"], atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="v_s must be"):
        adcgs(returns, torch.zeros(3), v_ref_next)


def test_pggs_is_zscored_returns() -> None:
    returns = torch.tensor([[[0.0, 1.0, 2.0, 3.0]]])
    std = math.sqrt(1.25)
    expect = (returns - 1.5) / (std + 1e-6)
    torch.testing.assert_close(pggs(returns)["advantage"], expect)


def test_actor_loss_value_and_detach() -> None:
    logp = torch.tensor([[[1.0, 2.0]], [[3.0, -1.0]]], requires_grad=True)
    adv = torch.tensor([[[1.0, -1.0]], [[0.5, 2.0]]], requires_grad=True)
    loss = actor_loss(logp, adv)
    assert loss.item() == pytest.approx(-(1 - 2 + 1.5 - 2) / 4)
    loss.backward()
    assert adv.grad is None
    torch.testing.assert_close(logp.grad, -adv.detach() / 4)
    w = torch.tensor([1.0, 0.0])
    assert actor_loss(logp, adv, w).item() == pytest.approx(-(1 - 2) / 2)


def test_critic_loss_value_and_detach() -> None:
    v_s = torch.tensor([1.0, 0.0], requires_grad=True)
    target = torch.tensor([[[2.0, 0.0]], [[1.0, 3.0]]], requires_grad=True)
    loss = critic_loss(v_s, target)
    assert loss.item() == pytest.approx((1 + 1 + 1 + 9) / 4)
    loss.backward()
    assert target.grad is None
    torch.testing.assert_close(v_s.grad, torch.tensor([0.0, -2.0]))
    assert critic_loss(v_s, target, torch.tensor([0.0, 1.0])).item() == pytest.approx(5.0)


def test_bc_nll_hand_computation() -> None:
    mu = torch.tensor([[[0.0, 0.0], [1.0, 1.0]], [[0.0, 0.0], [0.0, 0.0]]])
    sigma = torch.tensor([[1.0, 2.0], [0.5, 1.0]])
    expert = torch.tensor([[[1.0, 0.0], [1.0, 3.0]], [[0.0, 1.0], [5.0, 5.0]]])
    mask = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    # nll = ||a - mu||^2 / (2 s^2) + 2 log s + log 2pi
    n00 = 0.5 + 0.0 + LOG2PI
    n01 = 4 / 8 + 2 * math.log(2.0) + LOG2PI
    n10 = 1 / 0.5 + 2 * math.log(0.5) + LOG2PI
    assert bc_nll(mu, sigma, expert, mask).item() == pytest.approx(((n00 + n01) + n10) / 2, rel=1e-6)


def test_imitation_l1_masked() -> None:
    pred = torch.tensor([[[1.0, 2.0], [0.0, 0.0]]])
    expert = torch.tensor([[[0.0, 0.0], [10.0, 10.0]]])
    assert imitation_l1(pred, expert, torch.tensor([[1.0, 0.0]])).item() == pytest.approx(1.5)
    assert imitation_l1(pred, expert, torch.tensor([[1.0, 1.0]])).item() == pytest.approx(23 / 4)
    assert imitation_l1(pred, expert, torch.zeros(1, 2)).item() == 0.0


def test_world_model_mse_detach_and_weight() -> None:
    pred = torch.zeros(2, 3, 4, requires_grad=True)
    target = torch.stack([torch.ones(3, 4), 3 * torch.ones(3, 4)]).requires_grad_()
    assert world_model_mse(pred, target).item() == pytest.approx(5.0)
    loss = world_model_mse(pred, target, torch.tensor([1.0, 0.0]))
    assert loss.item() == pytest.approx(1.0)
    loss.backward()
    assert target.grad is None
    assert pred.grad[1].abs().sum() == 0 and pred.grad[0].abs().sum() > 0
    assert world_model_mse(pred, target, torch.zeros(2)).item() == 0.0


def test_ppo_lite_clipping() -> None:
    adv = torch.tensor([[[1.0, -1.0]]])
    old = torch.zeros(1, 1, 2)
    assert ppo_lite_loss(old.clone(), old, adv).item() == pytest.approx(0.0)  # ratio 1: -mean(A)
    new = torch.tensor([[[math.log(2.0), math.log(0.5)]]], requires_grad=True)
    loss = ppo_lite_loss(new, old, adv, clip=0.2)
    # A=+1, r=2 -> min(2, 1.2) = 1.2 ; A=-1, r=0.5 -> min(-0.5, -0.8) = -0.8
    assert loss.item() == pytest.approx(-(1.2 - 0.8) / 2)
    loss.backward()
    assert torch.equal(new.grad, torch.zeros(1, 1, 2))  # both clipped
    new2 = torch.tensor([[[0.1, 0.0]]], requires_grad=True)
    ppo_lite_loss(new2, old, adv).backward()
    assert new2.grad[0, 0, 0].item() == pytest.approx(-math.exp(0.1) / 2)


def test_cql_penalty_value() -> None:
    q_data = torch.tensor([1.0, 0.0])
    q_sampled = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    expect = ((math.log(2.0) - 1.0) + (1.0 + math.log(2.0) - 0.0)) / 2
    assert cql_penalty(q_data, q_sampled, alpha=2.0).item() == pytest.approx(2.0 * expect)
    with pytest.raises(ValueError, match="cql_penalty"):
        cql_penalty(q_data, torch.zeros(3, 2))
