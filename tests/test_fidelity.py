"""The switches that restore the authors' release (issue 23, docs/fidelity.md), each asserting the
values it claims, and the two presets: coirl.yaml (the paper's method) and coirl_release.yaml."""

from __future__ import annotations

import math

import pytest
import torch

from coirl.model.perception import LatentExtractor, PositionEncoder
from coirl.rewards import RewardConfig, compute_rewards
from coirl.rl.losses import imitation_l1
from tests.batch_factory import lidar2img_rig, make_batch
from tests.conftest import composed_config
from tests.test_module import TINY, tiny_module


def _inputs(b: int = 2, hw: tuple[int, int] = (2, 3), d: int = 16):
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(b, 6, hw[0] * hw[1], d, generator=g)
    l2i = lidar2img_rig(96, 64)[None].expand(b, 6, 4, 4)
    return feats, hw, l2i, (64, 96)


def test_release_view_decoder_reads_queries_as_tgt_and_feat_plus_pos_as_memory():
    torch.manual_seed(0)
    lx = LatentExtractor(embed_dims=16, num_heads=2, ffn_dims=32, dropout=0.0, queries_per_view=3, depth_bins=4,
                         decoder="release").eval()
    feats, hw, l2i, img_hw = _inputs()
    out = lx(feats, hw, l2i, img_hw)
    pos = lx.position_encoder(l2i, hw, img_hw)
    for v in range(6):  # tgt = the view's queries, memory = feat + pos (keys and values)
        dec = lx.view_decoders[v]
        assert isinstance(dec, torch.nn.TransformerDecoder) and dec.norm is None and len(dec.layers) == 1
        want = dec(lx.view_queries[v].expand(2, -1, -1), feats[:, v] + pos[:, v])
        torch.testing.assert_close(out[:, 3 * v:3 * (v + 1)], want)
    # the six view decoders are copies of one layer (the release's identical start); std-1 queries
    s0 = lx.view_decoders[0].state_dict()
    assert all(torch.equal(s0[k], lx.view_decoders[v].state_dict()[k]) for v in range(1, 6) for k in s0)
    assert 0.8 < lx.view_queries.std().item() < 1.2
    detr = LatentExtractor(embed_dims=16, num_heads=2, ffn_dims=32, queries_per_view=3, depth_bins=4)
    assert detr.view_queries.std().item() < 0.05  # ours: x 0.02
    # the memory carries the positions in the values too: another pos changes the release's output
    # for the same keys' content, where ours reads values = feats only
    shifted = l2i.clone()
    shifted[..., 0, 3] += 5.0
    assert not torch.allclose(lx(feats, hw, shifted, img_hw), out)


def test_release_waypoint_decoder_and_critic_value_query():
    m = tiny_module(query_decoder="release").eval()
    actor = m.actors["il"]
    tokens = torch.randn(2, 6, 16, generator=torch.Generator().manual_seed(1))
    assert isinstance(actor.waypoint_decoder, torch.nn.TransformerDecoder)
    want = actor.waypoint_decoder(actor.waypoint_queries.expand(2, -1, -1), tokens)
    torch.testing.assert_close(actor.waypoints(tokens), want)
    assert 0.5 < m.critic.value_query.abs().mean().item() < 1.5  # std 1 (ours: 0.02)
    assert tiny_module().critic.value_query.abs().mean().item() < 0.05
    b = make_batch()
    parts, _, _ = m.losses(b, 0)
    assert all(torch.isfinite(v) for v in parts.values())


def test_depth_bins_start_where_configured():
    rel = PositionEncoder(16, num_bins=64, depth_range=61.2, depth_start=0.0)
    ours = PositionEncoder(16, num_bins=64, depth_range=61.2, depth_start=1.0)
    assert rel.depths[0].item() == 0.0 and ours.depths[0].item() == 1.0
    bin_size = 61.2 / (64 * 65)  # LID: start + bin * i (i + 1)
    assert rel.depths[-1].item() == pytest.approx(bin_size * 63 * 64)
    assert torch.isfinite(rel.coords3d(lidar2img_rig(96, 64)[None], (2, 3), (64, 96))).all()
    assert tiny_module(depth_start=0.0).actors["il"].latent.position_encoder.depths[0].item() == 0.0


def test_swin_regularisation_switches():
    from coirl.model.perception import _SwinTrunk

    rel = _SwinTrunk(dropout=0.2, drop_path=0.1)
    drops = [m.p for m in rel.modules() if isinstance(m, torch.nn.Dropout)]
    assert drops and set(drops) == {0.2}  # attention projection, MLP, after the patch embedding
    assert isinstance(rel.features[0][-1], torch.nn.Dropout)
    depths = [m.p for m in rel.modules() if type(m).__name__ == "StochasticDepth"]
    assert len(depths) == 12 and depths[-1] == pytest.approx(0.1) and depths[0] == 0.0
    ours = _SwinTrunk()
    assert {m.p for m in ours.modules() if isinstance(m, torch.nn.Dropout)} <= {0.0}
    assert [m.p for m in ours.modules() if type(m).__name__ == "StochasticDepth"][-1] == pytest.approx(0.2)
    import torchvision

    assert rel.state_dict().keys() == {k for k in torchvision.models.swin_t().state_dict() if not k.startswith("head.")}


def test_l1_normalisation_on_a_partial_future():
    pred = torch.zeros(2, 6, 2)
    expert = torch.ones(2, 6, 2)
    mask = torch.ones(2, 6)
    mask[1, 2:] = 0.0  # sample 1: 2 valid steps of 6
    # valid: 2 * (12 + 4) / (2 * (6 + 2)) = 1; all: (12 + 4) * ... / 24 entries
    assert imitation_l1(pred, expert, mask, "valid").item() == pytest.approx(1.0)
    assert imitation_l1(pred, expert, mask, "all").item() == pytest.approx((12 + 4) / 24)
    assert imitation_l1(pred, expert, torch.ones(2, 6), "all").item() == imitation_l1(pred, expert, torch.ones(2, 6)).item()


def _colliding_batch() -> tuple[dict, torch.Tensor]:
    """One sample whose plan drives into a parked car 6 m ahead (the expert stops short)."""
    b = make_batch(B=2, A=1, seed=5)
    b["ego_fut_trajs"] = torch.tensor([[0.0, 0.5]]).repeat(2, 6, 1)
    b["agent_fut_boxes"] = torch.tensor([0.0, 6.0, 4.5, 1.9, math.pi / 2]).repeat(2, 1, 6, 1)
    b["agent_fut_masks"] = torch.ones(2, 1, 6)
    b["agent_valid"] = torch.ones(2, 1, dtype=torch.bool)
    b["agent_eval_mask"] = torch.ones(2, 1, dtype=torch.bool)
    b["agent_cls"] = torch.zeros(2, 1, dtype=b["agent_cls"].dtype)  # vehicle
    b["fut_valid_flag"] = torch.tensor([True, False])
    plan = torch.tensor([[0.0, 2.0]]).repeat(2, 1, 6, 1)  # 2 m per step: reaches the car at step 3
    return b, plan


def test_collision_reward_skips_incomplete_futures_only_with_the_release_switch():
    b, plan = _colliding_batch()
    ours = compute_rewards(plan, b, RewardConfig(map=False))["collision"]
    assert (ours[:, 0] == 0).any(dim=-1).tolist() == [True, True]  # both samples collide
    rel = compute_rewards(plan, b, RewardConfig(map=False, collision_needs_fut_valid=True))["collision"]
    assert (rel[0] == ours[0]).all() and (rel[1] == 1.0).all()  # fut_valid False: not checked


def test_raster_collision_reward_is_the_metrics_raster():
    from coirl.metrics import planning_errors

    b, plan = _colliding_batch()
    b["fut_valid_flag"] = torch.tensor([True, True])
    raster = compute_rewards(plan, b, RewardConfig(map=False, collision_box="raster", collision_agents="metric"))
    col = planning_errors(plan[:, 0], b, protocol="raster")["col"]  # plan hits, expert exempt
    assert torch.equal(1.0 - raster["collision"][:, 0], col) and col.sum() > 0
    group = torch.stack([plan[:, 0], torch.zeros_like(plan[:, 0])], dim=1)  # M = 2: a standing plan
    two = compute_rewards(group, b, RewardConfig(map=False, collision_box="raster"))["collision"]
    assert (two[:, 1] == 1.0).all() and torch.equal(two[:, 0], raster["collision"][:, 0])


def test_pggs_release_form_truncates_each_group_at_its_step():
    from coirl import objective
    from coirl.rl import advantages as adv_fns

    torch.manual_seed(0)
    m = tiny_module(rl_method="pggs", pggs_form="release", group_size=4)
    b = make_batch()
    cur = m.planner.perceive_all(b["img"], b["lidar2img"], b["ego_fut_cmd"])["rl"]
    torch.manual_seed(3)
    ro, rewards, _ = objective.rollout(m.planner, m.nets, b, cur, m.reward_cfg, m.hparams)
    terms, _, adv = objective.pggs(m.nets, ro, b, m.reward_cfg, m.hparams)
    want = 0.0
    for i in range(6):  # group i: rewards and log pi of steps 0..i, the six groups' losses summed
        r_i = rewards[:, i, :, : i + 1].sum(-1)
        a_i = adv_fns.group_zscore(r_i)
        torch.testing.assert_close(adv[:, i], a_i)
        want = want - (a_i * ro.logp_steps[:, i, :, : i + 1].sum(-1)).mean()
    torch.testing.assert_close(terms["act"], want)
    with pytest.raises(ValueError, match="step_aware"):
        tiny_module(rl_method="pggs", pggs_form="release", sampling="naive")


def test_single_optimizer_clips_every_parameter_together():
    m = tiny_module(optimizer="single")
    opts, _ = m.configure_optimizers()
    assert len(opts) == 1 and len(tiny_module().configure_optimizers()[0]) == 2
    ids = {id(p) for g in opts[0].param_groups for p in g["params"]}
    assert ids == {id(p) for p in m.parameters() if p.requires_grad}
    assert opts[0].param_groups[0]["initial_lr"] == pytest.approx(m.hparams.lr * m.hparams.backbone_lr_mult)
    with pytest.raises(ValueError, match="rl_lr"):
        tiny_module(optimizer="single", rl_lr=1e-3)


def test_presets_name_what_they_are():
    paper = composed_config("configs/coirl.yaml")
    release = composed_config("configs/coirl_release.yaml")
    law = composed_config("configs/law.yaml")
    arch = {"query_decoder": "release", "depth_start": 0.0, "backbone_dropout": 0.2, "backbone_drop_path": 0.1,
            "imitation_norm": "all"}
    for cfg in (paper, release, law):  # items 1-4: the release's architecture and losses
        assert {k: cfg["model"][k] for k in arch} == arch
    # the paper's method: the score function, our reward decisions, one optimiser per side
    assert paper["model"]["pg_estimator"] == "score_function" and paper["model"]["optimizer"] == "per_side"
    assert paper["model"]["reward"]["collision_box"] == "oriented" and paper["model"]["reward"]["map"]
    assert not paper["model"]["reward"]["collision_needs_fut_valid"] and not paper["model"]["reward"]["range_box"]
    # everything the release does
    r = release["model"]
    assert (r["pg_estimator"], r["optimizer"]) == ("release", "single")
    assert r["reward"]["collision_box"] == "raster" and r["reward"]["collision_needs_fut_valid"]
    assert r["reward"]["range_box"] and not r["reward"]["map"] and r["grad_clip"] == 35.0
    assert r["reward"]["imitation_on"] == "position" and r["reward"]["collision_agents"] == "metric"
    wo_wm = composed_config("configs/ablations/coirl_wo_wm.yaml")["model"]  # item 7: the release's w/o wm path
    assert (wo_wm["rl_method"], wo_wm["pggs_form"], wo_wm["reward"]["imitation_on"]) == ("pggs", "release", "displacement")
    demo = composed_config("configs/demo.yaml")["model"]  # the demo keeps ours
    assert (demo["query_decoder"], demo["depth_start"], demo["imitation_norm"]) == ("detr", 1.0, "valid")


def test_release_presets_train_the_global_batch_of_8():
    """The release: 8 GPUs x 1 sample, fp32 with TF32, deterministic. coirl_release.yaml: 1 device
    x 8; its 8-GPU overlay: 8 x 1 with TF32 and deterministic kernels (tests/test_release_batch.py:
    the same update); the iteration counts stay the release's."""
    one = composed_config("configs/coirl_release.yaml")
    eight = composed_config("configs/coirl_release_8gpu.yaml")
    for cfg in (one, eight):
        assert cfg["trainer"]["devices"] * cfg["data"]["batch_size"] == 8
        assert cfg["trainer"]["precision"] == "32-true" and cfg["trainer"]["num_nodes"] == 1
        assert (cfg["model"]["warmup_steps"], cfg["competition"]["every_n_steps"]) == (500, 100)
    assert (one["trainer"]["devices"], one["tf32"], one["trainer"]["deterministic"]) == (1, False, False)
    assert (eight["trainer"]["strategy"], eight["tf32"], eight["trainer"]["deterministic"]) == ("ddp", True, True)


def test_tf32_switch_sets_matmul_and_cudnn(tiny_world, tmp_path):
    """``--tf32 true`` turns both of torch's TF32 flags on (the release's torch 1.9 defaults);
    without it both are off, whatever they were: float32 throughout."""
    from coirl.cli import run
    from tests.conftest import cli_args

    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    try:
        for extra, want in ((("--tf32", "true"), True), ((), False)):
            torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = not want
            run(["validate", *cli_args(tiny_world, extra=("--trainer.default_root_dir", str(tmp_path), *extra))])
            assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == (want, want)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before
