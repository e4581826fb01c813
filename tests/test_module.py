"""CoIRLModule on schema-valid random batches: gradient flow of each loss, strategies, NaN guard."""

from __future__ import annotations

import pytest
import torch

from coirl.module import CoIRLModule
from tests.batch_factory import make_batch

TINY = dict(
    backbone="small_cnn", small_cnn_channels=(8, 16), embed_dims=16, num_heads=2, ffn_dims=32, dropout=0.0,
    queries_per_view=1, depth_bins=4, group_size=4, wm_layers=1, critic_layers=1,
)


def tiny_module(**kw) -> CoIRLModule:
    torch.manual_seed(0)
    return CoIRLModule(**{**TINY, **kw})


def _touched(module: torch.nn.Module) -> bool:
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


def _grads(m: CoIRLModule, loss: torch.Tensor) -> dict[str, bool]:
    m.zero_grad(set_to_none=True)
    loss.backward()
    return {
        "backbone": any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.encoder.backbone_parameters()),
        "il": _touched(m.actors["il"]),
        "rl": _touched(m.actors["rl"]),
        "critic": _touched(m.critic),
        "wm": _touched(m.world_model),
        "ref": _touched(m.reference_critic),
    }


def _outputs(m: CoIRLModule, batch: dict) -> dict:
    return {n: m.perceive(n, batch["img"], batch["lidar2img"], batch["ego_fut_cmd"]) for n in m.actors}


def test_actor_loss_reaches_rl_actor_and_backbone_only():
    m = tiny_module()
    b = make_batch()
    outs = _outputs(m, b)
    losses, _ = m.rl_losses(b, outs["rl"])
    g = _grads(m, losses["act"])
    assert g == {"backbone": True, "il": False, "rl": True, "critic": False, "wm": False, "ref": False}


def test_critic_loss_reaches_only_the_critic():
    m = tiny_module()
    b = make_batch()
    losses, _ = m.rl_losses(b, _outputs(m, b)["rl"])
    g = _grads(m, losses["cri"])
    assert g == {"backbone": False, "il": False, "rl": False, "critic": True, "wm": False, "ref": False}


def test_bc_loss_reaches_rl_actor_and_backbone():
    m = tiny_module()
    b = make_batch()
    losses, _ = m.rl_losses(b, _outputs(m, b)["rl"])
    g = _grads(m, losses["bc"])
    assert g["rl"] and g["backbone"] and not (g["il"] or g["critic"] or g["wm"])


def test_world_model_loss_reaches_world_model_and_il_side_only():
    m = tiny_module()
    b = make_batch()
    il = m.il_losses(b, _outputs(m, b)["il"], "il")
    g = _grads(m, il["wm"])
    assert g == {"backbone": True, "il": True, "rl": False, "critic": False, "wm": True, "ref": False}


@pytest.mark.parametrize("state_grad", [True, False])
def test_world_model_loss_reaches_perception_through_the_state_only_with_wm_state_grad(state_grad):
    m = tiny_module(wm_state_grad=state_grad)
    with torch.no_grad():  # cut the trajectory input, so only the state path is left
        m.world_model.fuse[0].weight[:, m.hparams.embed_dims:] = 0.0
    b = make_batch()
    il = m.il_losses(b, _outputs(m, b)["il"], "il")
    g = _grads(m, il["wm"])
    assert g["wm"] and g["backbone"] == state_grad and g["il"] == state_grad


@pytest.mark.parametrize("strategy", ["decoupled", "loss_merging", "interval", "two_stage", "pure_il", "pure_rl"])
def test_strategies_build_the_right_actors(strategy):
    m = tiny_module(strategy=strategy, deploy_actor="rl" if strategy == "pure_rl" else "il")
    expected = {"decoupled": {"il", "rl"}, "pure_rl": {"rl"}}.get(strategy, {"il"})
    assert set(m.actors) == expected
    assert (m.critic is None) == (strategy == "pure_il")


def test_active_losses_schedule():
    assert [tiny_module(strategy="interval").active_losses(s) for s in range(3)] == [(True, False), (False, True), (True, False)]
    ts = tiny_module(strategy="two_stage", rl_start_step=5)
    assert ts.active_losses(4) == (True, False) and ts.active_losses(5) == (False, True)


def test_bad_option_is_clear_error():
    with pytest.raises(ValueError, match="model.strategy='mixed'"):
        tiny_module(strategy="mixed")
    with pytest.raises(ValueError, match="model.reward"):
        tiny_module(reward={"no_such_term": True})


@pytest.mark.parametrize("method", ["pggs", "ppo_lite", "cql"])
def test_rl_methods_give_finite_losses(method):
    m = tiny_module(rl_method=method, sampling="naive" if method == "pggs" else "step_aware")
    b = make_batch()
    losses, diag = m.rl_losses(b, _outputs(m, b)["rl"])
    assert all(torch.isfinite(v) for v in losses.values()) and "act" in losses


@pytest.mark.parametrize("fusion", ["early", "tokens"])
def test_temporal_variant_uses_past_frames(fusion):
    m = tiny_module(num_past_frames=2, temporal_fusion=fusion)
    assert (m.temporal is None) == (fusion == "early")
    assert m.encoder.in_frames == (3 if fusion == "early" else 1)
    b = make_batch(past=2)
    out = m.perceive("il", b["img"], b["lidar2img"], b["ego_fut_cmd"], b["img_past"])
    for p in range(2):  # each past frame changes the plan
        shifted = b["img_past"].clone()
        shifted[:, p] += 1.0
        out2 = m.perceive("il", b["img"], b["lidar2img"], b["ego_fut_cmd"], shifted)
        assert not torch.allclose(out["mu"], out2["mu"])
    with pytest.raises(ValueError, match="img_past"):
        m.perceive("il", b["img"], b["lidar2img"], b["ego_fut_cmd"], None)
    with pytest.raises(ValueError, match="img_past"):
        m.perceive("il", b["img"], b["lidar2img"], b["ego_fut_cmd"], b["img_past"][:, :1])
    # the world model's T-3 frame is perceived with its own past frames
    wm = m.wm_loss(b, out, "il")
    wm2 = m.wm_loss(dict(b, img_prev_past=b["img_prev_past"] + 1.0), out, "il")
    assert torch.isfinite(wm) and not torch.allclose(wm, wm2)
    parts, _, _ = m.compute_losses(b, 0)
    assert all(torch.isfinite(v) for v in parts.values())


def test_early_fusion_keeps_loaded_weights_single_frame():
    from coirl.model.perception import inflate_first_conv

    conv = torch.nn.Conv2d(3, 8, 3, padding=1)
    wide = inflate_first_conv(conv, 3, zero_past=True)
    x = torch.randn(2, 3, 10, 12)
    past = torch.randn(2, 6, 10, 12)
    torch.testing.assert_close(wide(torch.cat([x, past], 1)), conv(x))
    drawn = inflate_first_conv(conv, 2, zero_past=False)
    assert drawn.in_channels == 6 and torch.equal(drawn.weight[:, :3], conv.weight)
    assert drawn.weight[:, 3:].abs().sum() > 0


def test_rl_actor_can_start_as_a_copy_of_the_il_actor():
    m = tiny_module(rl_init_from_il=True)
    il, rl = m.actors["il"].state_dict(), m.actors["rl"].state_dict()
    assert all(torch.equal(il[k], rl[k]) for k in il)
    m2 = tiny_module()
    assert not torch.equal(m2.actors["il"].planning_head[0].weight, m2.actors["rl"].planning_head[0].weight)


class _MeanTableDM:
    """Stands in for the datamodule: only the training set's mean table [3, n, 2]."""

    def __init__(self, table: torch.Tensor) -> None:
        self.table = table

    def mean_trajectory_per_command(self) -> torch.Tensor:
        return self.table


def _attach(m: CoIRLModule, dm) -> None:
    from types import SimpleNamespace

    m._trainer = SimpleNamespace(datamodule=dm)  # what _load_mean_table reads of the trainer


@pytest.mark.parametrize("anchor", ["none", "mean"])
def test_plan_anchor_offsets_every_mode_by_the_mean_table(anchor):
    m = tiny_module(plan_anchor=anchor, rl_method="ppo_lite").eval()
    b = make_batch()
    before = {n: m.perceive(n, b["img"], b["lidar2img"], b["ego_fut_cmd"])["modes"] for n in m.actors}
    table = torch.arange(36, dtype=torch.float32).reshape(3, 6, 2) / 10.0
    _attach(m, _MeanTableDM(table))
    m._load_mean_table()
    assert torch.equal(m.mean_traj_table, table)
    want = table if anchor == "mean" else torch.zeros(3, 6, 2)
    for n, actor in [*m.actors.items(), ("behaviour", m.behaviour_actor)]:
        assert torch.equal(actor.anchor, want), n
    for n in m.actors:  # the head's output is unchanged; the anchor is added to every mode
        after = m.perceive(n, b["img"], b["lidar2img"], b["ego_fut_cmd"])["modes"]
        torch.testing.assert_close(after - before[n], want.expand_as(after))
    # a checkpoint carries the anchors; the table is not loaded twice
    m2 = tiny_module(plan_anchor=anchor, rl_method="ppo_lite")
    m2.load_state_dict(m.state_dict())
    _attach(m2, _MeanTableDM(table + 1.0))
    m2._load_mean_table()
    assert torch.equal(m2.actors["il"].anchor, want) and torch.equal(m2.mean_traj_table, table)


def test_plan_anchor_bad_value_is_clear_error():
    with pytest.raises(ValueError, match="model.plan_anchor='median'"):
        tiny_module(plan_anchor="median")
    with pytest.raises(ValueError, match="needs n_modes=3"):
        tiny_module(plan_anchor="mean", n_modes=2)
