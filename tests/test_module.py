"""CoIRLModule on schema-valid random batches: gradient flow of each loss, strategies, NaN guard."""

from __future__ import annotations

import pytest
import torch

from coirl import objective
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
        "backbone": any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.planner.encoder.backbone_parameters()),
        "il": _touched(m.actors["il"]),
        "rl": _touched(m.actors["rl"]),
        "critic": _touched(m.critic),
        "wm": _touched(m.world_model),
        "ref": _touched(m.reference_critic),
    }


def _outputs(m: CoIRLModule, batch: dict, img_past=None) -> dict:
    """Every actor on frame T (the planner's encoder once)."""
    return m.planner.perceive_all(batch["img"], batch["lidar2img"], batch["ego_fut_cmd"], img_past,
                                  batch.get("ego_his_trajs"))


def _prev(m: CoIRLModule, batch: dict, names: list[str]) -> dict:
    """The actors ``names`` on frame T-3."""
    return m.planner.perceive_all(batch["img_prev"], batch["lidar2img_prev"], batch["ego_fut_cmd_prev"],
                                  batch.get("img_prev_past"), batch.get("ego_his_trajs_prev"), actors=names)


def _il_losses(m: CoIRLModule, batch: dict) -> dict:
    return objective.il_objective(m.world_model, batch, _outputs(m, batch)["il"], _prev(m, batch, ["il"])["il"], m.hparams)


def _rl_losses(m: CoIRLModule, batch: dict, cur: dict) -> tuple[dict, dict]:
    return objective.rl_objective(m.planner, m.nets, batch, cur, None, m.reward_cfg, m.hparams)


def _compute_losses(m: CoIRLModule, batch: dict, step: int):
    return m.losses(batch, step)


def test_actor_loss_reaches_rl_actor_and_backbone_only():
    m = tiny_module()
    b = make_batch()
    outs = _outputs(m, b)
    losses, _ = _rl_losses(m, b, outs["rl"])
    g = _grads(m, losses["act"])
    assert g == {"backbone": True, "il": False, "rl": True, "critic": False, "wm": False, "ref": False}


def test_critic_loss_reaches_only_the_critic():
    m = tiny_module()
    b = make_batch()
    losses, _ = _rl_losses(m, b, _outputs(m, b)["rl"])
    g = _grads(m, losses["cri"])
    assert g == {"backbone": False, "il": False, "rl": False, "critic": True, "wm": False, "ref": False}


def test_bc_loss_reaches_rl_actor_and_backbone():
    m = tiny_module()
    b = make_batch()
    losses, _ = _rl_losses(m, b, _outputs(m, b)["rl"])
    g = _grads(m, losses["bc"])
    assert g["rl"] and g["backbone"] and not (g["il"] or g["critic"] or g["wm"])


def test_world_model_loss_reaches_world_model_and_il_side_only():
    m = tiny_module()
    b = make_batch()
    il = _il_losses(m, b)
    g = _grads(m, il["wm"])
    assert g == {"backbone": True, "il": True, "rl": False, "critic": False, "wm": True, "ref": False}


@pytest.mark.parametrize("state_grad", [True, False])
def test_world_model_loss_reaches_perception_through_the_state_only_with_wm_state_grad(state_grad):
    m = tiny_module(wm_state_grad=state_grad)
    with torch.no_grad():  # cut the trajectory input, so only the state path is left
        m.world_model.fuse[0].weight[:, m.hparams.embed_dims:] = 0.0
    b = make_batch()
    il = _il_losses(m, b)
    g = _grads(m, il["wm"])
    assert g["wm"] and g["backbone"] == state_grad and g["il"] == state_grad


@pytest.mark.parametrize("strategy", ["decoupled", "loss_merging", "interval", "two_stage", "pure_il", "pure_rl"])
def test_strategies_build_the_right_actors(strategy):
    m = tiny_module(strategy=strategy, deploy_actor="rl" if strategy == "pure_rl" else "il")
    expected = {"decoupled": {"il", "rl"}, "pure_rl": {"rl"}}.get(strategy, {"il"})
    assert set(m.actors) == expected
    assert (m.critic is None) == (strategy == "pure_il")


def test_active_losses_schedule():
    assert [tiny_module(strategy="interval").strategy.active(s) for s in range(3)] == [(True, False), (False, True), (True, False)]
    ts = tiny_module(strategy="two_stage", rl_start_step=5).strategy
    assert ts.active(4, 5) == (True, False) and ts.active(5, 5) == (False, True)


def test_bad_option_is_clear_error():
    with pytest.raises(ValueError, match="model.strategy='mixed'"):
        tiny_module(strategy="mixed")
    with pytest.raises(ValueError, match="model.reward"):
        tiny_module(reward={"no_such_term": True})


@pytest.mark.parametrize("method", ["pggs", "ppo_lite", "cql"])
def test_rl_methods_give_finite_losses(method):
    m = tiny_module(rl_method=method, sampling="naive" if method == "pggs" else "step_aware")
    b = make_batch()
    losses, diag = _rl_losses(m, b, _outputs(m, b)["rl"])
    assert all(torch.isfinite(v) for v in losses.values()) and "act" in losses


@pytest.mark.parametrize("fusion", ["early", "tokens"])
def test_temporal_variant_uses_past_frames(fusion):
    m = tiny_module(num_past_frames=2, temporal_fusion=fusion)
    assert (m.planner.temporal is None) == (fusion == "early")
    assert m.planner.encoder.in_frames == (3 if fusion == "early" else 1)
    b = make_batch(past=2)
    out = _outputs(m, b, b["img_past"])["il"]
    for p in range(2):  # each past frame changes the plan
        shifted = b["img_past"].clone()
        shifted[:, p] += 1.0
        out2 = _outputs(m, b, shifted)["il"]
        assert not torch.allclose(out["mu"], out2["mu"])
    with pytest.raises(ValueError, match="img_past"):
        _outputs(m, b, None)
    with pytest.raises(ValueError, match="img_past"):
        _outputs(m, b, b["img_past"][:, :1])
    # the world model's T-3 frame is perceived with its own past frames
    wm = objective.wm_loss(m.world_model, out, _prev(m, b, ["il"])["il"])
    wm2 = objective.wm_loss(m.world_model, out, _prev(m, dict(b, img_prev_past=b["img_prev_past"] + 1.0), ["il"])["il"])
    assert torch.isfinite(wm) and not torch.allclose(wm, wm2)
    parts, _, _ = _compute_losses(m, b, 0)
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
    before = {n: o["modes"] for n, o in _outputs(m, b).items()}
    table = torch.arange(36, dtype=torch.float32).reshape(3, 6, 2) / 10.0
    _attach(m, _MeanTableDM(table))
    m._load_mean_table()
    assert torch.equal(m.mean_traj_table, table)
    want = table if anchor == "mean" else torch.zeros(3, 6, 2)
    for n, actor in [*m.actors.items(), ("behaviour", m.behaviour_actor)]:
        assert torch.equal(actor.anchor, want), n
    for n in m.actors:  # the head's output is unchanged; the anchor is added to every mode
        after = _outputs(m, b)[n]["modes"]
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


# ------------------------------------------------------------------ frame T-3 supervision (issue 13.2)
@pytest.mark.parametrize(
    "strategy, step, expect",
    [("decoupled", 0, {"imi_prev", "bc_prev"}), ("pure_il", 0, {"imi_prev"}), ("pure_rl", 0, {"bc_prev"}),
     ("loss_merging", 0, {"imi_prev", "bc_prev"}), ("interval", 0, {"imi_prev"}), ("interval", 1, {"bc_prev"}),
     ("two_stage", 0, {"imi_prev"}), ("two_stage", 1, {"bc_prev"})],
)
def test_prev_frame_losses_follow_the_roles_of_each_strategy(strategy, step, expect):
    kw = dict(strategy=strategy, rl_start_step=int(strategy == "two_stage"), deploy_actor="rl" if strategy == "pure_rl" else "il")
    m = tiny_module(**kw)
    parts, _, _ = _compute_losses(m, make_batch(), step)
    assert {k for k in parts if k.endswith("_prev")} == expect
    off = tiny_module(**kw, prev_frame_loss=False)
    assert not any(k.endswith("_prev") for k in _compute_losses(off, make_batch(), step)[0])


def test_prev_frame_loss_values_masks_and_one_encoding_of_frame_t3():
    from coirl.rl import losses as L

    m = tiny_module(beta=0.5, rl_weight=2.0).eval()  # eval: no dropout, so the forwards repeat exactly
    b = make_batch()
    b["ego_fut_masks_prev"][0, 3:] = 0.0
    calls = []
    m.planner.encoder.register_forward_hook(lambda *a: calls.append(1))
    torch.manual_seed(0)
    parts, _, _ = _compute_losses(m, b, 0)
    assert len(calls) == 2  # frame T once, frame T-3 once, for both actors
    prev = _prev(m, b, ["il", "rl"])
    want_imi = L.imitation_l1(prev["il"]["mu"], b["ego_fut_trajs_prev"], b["ego_fut_masks_prev"])
    want_bc = 2.0 * 0.5 * L.bc_nll(prev["rl"]["mu"], prev["rl"]["sigma"], b["ego_fut_trajs_prev"], b["ego_fut_masks_prev"])
    torch.testing.assert_close(parts["imi_prev"], want_imi)
    torch.testing.assert_close(parts["bc_prev"], want_bc)
    # T-3's own expert and masks are the targets: no valid step, no loss
    parts0, _, _ = _compute_losses(m, dict(b, ego_fut_masks_prev=torch.zeros_like(b["ego_fut_masks_prev"])), 0)
    assert parts0["imi_prev"].item() == 0.0 and parts0["bc_prev"].item() == 0.0


def test_prev_frame_losses_reach_their_actor_only():
    m = tiny_module()
    parts, _, _ = _compute_losses(m, make_batch(), 0)
    g = _grads(m, parts["imi_prev"])
    assert g == {"backbone": True, "il": True, "rl": False, "critic": False, "wm": False, "ref": False}
    parts, _, _ = _compute_losses(m, make_batch(), 0)
    g = _grads(m, parts["bc_prev"])
    assert g == {"backbone": True, "il": False, "rl": True, "critic": False, "wm": False, "ref": False}


def test_training_step_logs_the_prev_frame_losses():
    from types import SimpleNamespace

    m = tiny_module()
    logged: dict = {}
    m.log = lambda k, v, **kw: logged.__setitem__(k, v)  # noqa: E731
    opt = SimpleNamespace(zero_grad=lambda **kw: None, step=lambda: None, optimizer=None, param_groups=[{"lr": 0.1}])
    m.optimizers = lambda: opt  # noqa: E731
    m.lr_schedulers = lambda: None  # noqa: E731
    m.manual_backward = lambda loss: loss.backward()  # noqa: E731
    m.clip_gradients = lambda *a, **kw: None  # noqa: E731
    m._trainer = SimpleNamespace(strategy=SimpleNamespace(reduce_boolean_decision=lambda x, all: x), world_size=1,
                                 global_step=0)
    out = m.training_step(make_batch(), 0)
    assert {"train/loss_imi_prev", "train/loss_bc_prev"} <= set(logged)
    assert set(out["sigma"]) == {"rl"}  # the IL actor of decoupled has no stochastic head


# ------------------------------------------------------------------ every built parameter is trained (issue 13.9)
DEMO_LIKE = dict(il_mask="inverse", rl_mask="inverse", wm_state_grad=False, rl_init_from_il=True, num_past_frames=1,
                 motion="ground")


def _no_grad_params(m: CoIRLModule) -> list[str]:
    return [n for n, p in m.named_parameters() if p.requires_grad and p.grad is None]


@pytest.mark.parametrize("kw", [dict(DEMO_LIKE), dict(strategy="pure_il", il_mask="none"), dict(pg_estimator="release"),
                                dict(rl_method="pggs"), dict(rl_method="cql"), dict(strategy="loss_merging")],
                         ids=["demo", "law", "release", "pggs", "cql", "loss_merging"])
def test_one_backward_reaches_every_built_parameter(kw):
    m = tiny_module(**kw)
    b = make_batch(past=kw.get("num_past_frames", 0))
    parts, _, _ = _compute_losses(m, b, 0)
    sum(parts.values()).backward()
    assert _no_grad_params(m) == []
    assert m.idle.touch(m, sum(parts.values()))[1] == []


def test_law_builds_neither_sigma_head_nor_waypoint_attention_nor_critic():
    m = tiny_module(strategy="pure_il", il_mask="none")
    names = [n for n, _ in m.named_parameters()]
    assert not any("stochastic_head" in n or "waypoint_attn" in n for n in names)
    assert m.critic is None and m.reference_critic is None
    d = tiny_module()  # decoupled: the sigma head only on the RL actor
    assert d.actors["il"].stochastic_head is None and d.actors["rl"].stochastic_head is not None
    assert tiny_module(strategy="loss_merging").actors["il"].stochastic  # the one actor is also the RL actor
    assert tiny_module(rl_method="pggs").critic is None  # w/o wm reads no critic


def test_pggs_without_critic_keeps_the_ema_callback_harmless():
    from coirl.callbacks import EMACritic

    cb = EMACritic()
    cb.on_train_batch_end(None, tiny_module(rl_method="pggs"), None, None, 0)
    assert cb.updates == 0
    cb.on_train_batch_end(None, tiny_module(strategy="pure_il"), None, None, 0)  # LAW: no critic, inert too
    assert cb.updates == 0


@pytest.mark.parametrize("strategy, step", [("interval", 0), ("interval", 1), ("two_stage", 0)])
def test_idle_parameters_are_touched_then_left_without_gradient(strategy, step):
    m = tiny_module(strategy=strategy, rl_start_step=1)
    parts, _, _ = _compute_losses(m, make_batch(), step)
    total = sum(parts.values())
    total.backward(retain_graph=True)
    untouched = _no_grad_params(m)
    assert untouched  # these steps train a subset
    m.zero_grad(set_to_none=True)
    touched, idle = m.idle.touch(m, total, kind=tuple(sorted(parts)))
    assert touched.item() == total.item()
    touched.backward()
    assert _no_grad_params(m) == []  # plain DDP sees every parameter ...
    names = {id(p): n for n, p in m.named_parameters()}
    assert sorted(names[id(p)] for p in idle) == sorted(untouched)
    assert all(torch.equal(p.grad, torch.zeros_like(p)) for p in idle)  # ... with exactly zero gradient
    assert m.idle.touch(m, total, kind=tuple(sorted(parts)))[1] is idle  # the walk is cached per kind


def test_rl_init_from_il_copies_the_shared_tensors_when_the_actors_differ():
    m = tiny_module(rl_init_from_il=True, il_mask="none", rl_mask="inverse")
    il, rl = m.actors["il"].state_dict(), m.actors["rl"].state_dict()
    assert set(rl) - set(il) == {k for k in rl if k.startswith(("stochastic_head.", "waypoint_attn."))} != set()
    assert all(torch.equal(il[k], rl[k]) for k in il)


# ------------------------------------------------------------------ the release's policy gradient (issue 13.8)
@pytest.mark.parametrize("sampling", ["step_aware", "naive"])
def test_release_estimator_gives_the_rl_actor_no_actor_gradient(sampling):
    b = make_batch()
    # the expert near the initial plan, so the returns of a group spread (z-scores of nearly
    # equal returns are rounding noise over the std, and do not sum to zero to float precision)
    with torch.no_grad():
        b["ego_fut_trajs"] = _outputs(tiny_module(), b)["rl"]["mu"] + 0.3
    grads = {}
    for est in ("score_function", "release"):
        m = tiny_module(pg_estimator=est, sampling=sampling)
        torch.manual_seed(1)
        losses, _ = _rl_losses(m, b, _outputs(m, b)["rl"])
        m.zero_grad(set_to_none=True)
        losses["act"].backward()
        rl = m.actors["rl"]
        grads[est] = {k: max(p.grad.abs().max().item() for p in getattr(rl, k).parameters())
                      for k in ("planning_head", "stochastic_head")}
    assert min(grads["score_function"].values()) > 0.1
    assert grads["release"]["planning_head"] == 0.0  # (a - mu) cancels mu exactly
    # sigma: float32 rounding of the z-scores' zero sum is left (measured 5e-6; float64: test_rl.py)
    assert grads["release"]["stochastic_head"] < 1e-4 * grads["score_function"]["stochastic_head"]


def test_pg_estimator_bad_combinations_are_clear_errors():
    with pytest.raises(ValueError, match="model.pg_estimator='exact'"):
        tiny_module(pg_estimator="exact")
    with pytest.raises(ValueError, match="rl_method='ppo_lite'"):
        tiny_module(pg_estimator="release", rl_method="ppo_lite")
    with pytest.raises(ValueError, match="group_size must be >= 2"):
        tiny_module(pg_estimator="release", group_size=1)
    tiny_module(pg_estimator="release", rl_method="cql")  # CQL's actor term takes the release's log-probabilities


# ------------------------------------------------------------------ epochs (issue 13.3)
def test_law_and_its_ablations_train_24_epochs_like_coirl():
    from pathlib import Path

    import yaml

    from coirl.config import config_bases
    from tests.conftest import REPO

    def max_epochs(cfg: str) -> int | None:
        value = None
        for path in config_bases(str(REPO / cfg)):
            value = (yaml.safe_load(open(path)) or {}).get("trainer", {}).get("max_epochs", value)
        return value

    law = (REPO / "configs" / "law.yaml").resolve()
    law_based = [str(p.relative_to(REPO)) for p in (REPO / "configs").rglob("*.yaml")
                 if law in [Path(c).resolve() for c in config_bases(str(p))]]
    assert len(law_based) >= 4
    assert {cfg: max_epochs(cfg) for cfg in law_based} == {cfg: 24 for cfg in law_based}
    assert max_epochs("configs/coirl.yaml") == 24


@pytest.mark.parametrize("kind,dims", [("velocity", 2), ("history", 4)])
def test_ego_status_reaches_the_plan(kind, dims):
    """model.ego_status feeds ego_his_trajs (and T-3's ego_his_trajs_prev) to every actor; with
    none (the paper) the plan does not depend on it."""
    from coirl.model.actor import ego_status_features

    b = make_batch(B=2)
    his = torch.tensor([[[0.0, 1.0], [0.5, 2.0]]]).expand(2, 2, 2)
    assert torch.equal(ego_status_features(his, "velocity"), torch.tensor([[1.0, 4.0]] * 2))
    assert torch.equal(ego_status_features(his, "history"), torch.tensor([[0.0, 2.0, 1.0, 4.0]] * 2))
    torch.manual_seed(0)
    m = CoIRLModule(**{**TINY, "ego_status": kind})
    assert all(a.ego_embed[0].in_features == dims for a in m.actors.values())
    m.eval()
    with torch.no_grad():
        p0 = m.planner.plan_batch(b)
        b2 = dict(b, ego_his_trajs=b["ego_his_trajs"] * 2.0)
        p1 = m.planner.plan_batch(b2)
    assert all(not torch.allclose(p0[n], p1[n]) for n in m.actors)
    parts, _, _ = _compute_losses(m, b, 0)  # the T-3 paths read ego_his_trajs_prev
    sum(parts.values()).backward()
    assert all(p.grad is not None for a in m.actors.values() for p in a.ego_embed.parameters())
    with pytest.raises(ValueError, match="ego_his_trajs"):
        m.planner.perceive_all(b["img"], b["lidar2img"], b["ego_fut_cmd"])
    with pytest.raises(ValueError, match="model.ego_status"):
        CoIRLModule(**{**TINY, "ego_status": "speed"})
    torch.manual_seed(0)
    plain = CoIRLModule(**TINY).eval()
    with torch.no_grad():
        assert all(torch.equal(plain.planner.plan_batch(b)[n], plain.planner.plan_batch(b2)[n]) for n in plain.actors)


def test_train_slice_metrics_are_logged_apart_from_val():
    """Loader 1 of validation (the train slice) updates train_slice/* metrics only."""
    m = CoIRLModule(**TINY).eval()
    b = make_batch(B=2)
    with torch.no_grad():
        m.validation_step(b, 0, dataloader_idx=1)
    assert m._slice_seen
    assert int(m.metrics["trainslice_il"].compute()["train_slice/il/count"]) == 2
    assert m.metrics["val_il"].update_count == 0


def test_policy_gradient_off_zeroes_the_actor_term_and_keeps_every_other():
    """``model.policy_gradient false`` (issue 31's control): the weighted actor term is 0 and sends
    no gradient, while the critic and BC terms equal those of the same module with it on (beta
    kept), to the last bit."""
    b = make_batch()
    on = tiny_module()
    off = tiny_module(policy_gradient=False)
    torch.manual_seed(1)
    parts_on, _ = _rl_losses(on, b, _outputs(on, b)["rl"])
    torch.manual_seed(1)
    parts_off, _ = _rl_losses(off, b, _outputs(off, b)["rl"])
    assert float(parts_on["act"]) != 0.0 and float(parts_off["act"]) == 0.0
    for k in ("cri", "bc"):
        assert torch.equal(parts_on[k], parts_off[k]), k
    assert _grads(off, parts_off["act"] + parts_off["bc"])["rl"] is True  # BC still trains the RL actor
    parts_off, _ = _rl_losses(off, b, _outputs(off, b)["rl"])
    assert _grads(off, parts_off["act"]) == {"backbone": False, "il": False, "rl": False, "critic": False,
                                             "wm": False, "ref": False}
