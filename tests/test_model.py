"""Tests of coirl.model: shapes, masks, heads, position encoding, world model fitting."""

from __future__ import annotations

import math

import pytest
import torch
import torchvision
from torch import nn

from coirl.model import (
    Actor,
    Critic,
    ImageEncoder,
    LatentExtractor,
    LatentWorldModel,
    PositionEncoder,
    waypoint_mask,
)

D = 32
SMALL = dict(num_heads=4, ffn_dims=64, dropout=0.0)
LATENT = dict(queries_per_view=2, depth_bins=8)
IMG_HW = (96, 160)


def make_lidar2img(b: int = 1, v: int = 6, img_hw: tuple[int, int] = IMG_HW) -> torch.Tensor:
    """Pinhole cameras at the lidar origin, facing yaws spaced 60 deg apart (front first)."""
    h, w = img_hw
    k = torch.eye(4)
    k[0, 0] = k[1, 1] = w / 2
    k[0, 2], k[1, 2] = w / 2, h / 2
    mats = []
    for i in range(v):
        phi = math.pi / 2 - i * (2 * math.pi / v)  # forward direction angle from +x
        fwd = torch.tensor([math.cos(phi), math.sin(phi), 0.0])
        right = torch.tensor([math.sin(phi), -math.cos(phi), 0.0])
        down = torch.tensor([0.0, 0.0, -1.0])
        l2c = torch.eye(4)
        l2c[:3, :3] = torch.stack([right, down, fwd])
        mats.append(k @ l2c)
    return torch.stack(mats).expand(b, v, 4, 4).clone()


def small_actor(mask: str = "none", **kw) -> Actor:
    torch.manual_seed(0)
    return Actor(D, mask=mask, latent=dict(LATENT), **SMALL, **kw)


def test_waypoint_mask_values() -> None:
    inv = waypoint_mask("inverse", 3)
    ar = waypoint_mask("ar", 3)
    assert inv.tolist() == [[False, False, False], [True, False, False], [True, True, False]]
    assert ar.tolist() == [[False, True, True], [False, False, True], [False, False, False]]
    assert waypoint_mask("none", 3) is None
    with pytest.raises(ValueError, match="allowed: none, ar, inverse"):
        waypoint_mask("causal", 3)
    with pytest.raises(ValueError, match="allowed"):
        Actor(D, mask="bogus", latent=dict(LATENT), **SMALL)


def test_image_encoder_small_cnn_shapes_and_backbone_params() -> None:
    enc = ImageEncoder("small_cnn", D)
    feats, hw = enc(torch.randn(2, 6, 3, *IMG_HW))
    assert hw == (6, 10)  # stride 16
    assert feats.shape == (2, 6, 60, D)
    n_backbone = sum(p.numel() for p in enc.backbone_parameters())
    n_all = sum(p.numel() for p in enc.parameters())
    assert n_all - n_backbone == sum(p.numel() for p in enc.proj.parameters())
    with pytest.raises(ValueError, match="allowed: swin_t"):
        ImageEncoder("vgg", D)
    with pytest.raises(ValueError, match=r"\[B, V, 3, H, W\]"):
        enc(torch.randn(2, 3, 96, 160))


@pytest.mark.parametrize(
    "name,size,hw", [("resnet18", (64, 96), (2, 3)), ("swin_t", (64, 64), (2, 2)), ("resnet50", (64, 64), (2, 2))]
)
def test_torchvision_backbones_construct_and_run(name: str, size: tuple[int, int], hw: tuple[int, int]) -> None:
    enc = ImageEncoder(name, D)
    feats, out_hw = enc(torch.randn(1, 1, 3, *size))
    assert out_hw == hw
    assert feats.shape == (1, 1, hw[0] * hw[1], D)
    assert enc.proj.in_features == {"resnet18": 512, "swin_t": 768, "resnet50": 2048}[name]
    assert torch.isfinite(feats).all()


@pytest.mark.parametrize("name,size", [("resnet18", (64, 96)), ("swin_t", (64, 64)), ("small_cnn", (32, 48))])
def test_early_fusion_stacks_past_frames_on_every_backbone(name: str, size: tuple[int, int]) -> None:
    torch.manual_seed(0)
    enc = ImageEncoder(name, D, in_frames=3).eval()
    img, past = torch.randn(1, 2, 3, *size), torch.randn(1, 2, 2, 3, *size)
    feats, _ = enc(img, past)
    moved = past.clone()
    moved[:, 1] += 1.0  # frame T-2 only
    assert not torch.allclose(enc(img, moved)[0], feats)
    with pytest.raises(ValueError, match="data.num_past_frames=2"):
        enc(img)
    with pytest.raises(ValueError, match="single-frame"):
        ImageEncoder(name, D)(img, past[:, :1])


def test_frozen_bn_and_weights_loading(tmp_path) -> None:
    enc = ImageEncoder("resnet18", D, frozen_bn=True)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())
    # a torchvision-layout checkpoint (with its classifier) loads into the trunk
    net = torchvision.models.resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save(net.state_dict(), path)
    enc2 = ImageEncoder("resnet18", D, weights=str(path))
    assert torch.equal(enc2.backbone.conv1.weight, net.conv1.weight)
    assert torch.equal(enc2.backbone.layer4[1].bn2.running_var, net.layer4[1].bn2.running_var)
    # early fusion on loaded weights: frame T keeps them, the past frame starts at zero
    enc3 = ImageEncoder("resnet18", D, weights=str(path), in_frames=2)
    assert torch.equal(enc3.backbone.conv1.weight[:, :3], net.conv1.weight)
    assert not enc3.backbone.conv1.weight[:, 3:].any()
    with pytest.raises(RuntimeError, match="does not match the backbone"):
        ImageEncoder("small_cnn", D, weights=str(path))
    with pytest.raises(FileNotFoundError, match="option `weights`"):
        ImageEncoder("small_cnn", D, weights=str(tmp_path / "missing.pth"))


def test_position_encoder_geometry_finite_and_view_dependent() -> None:
    pe = PositionEncoder(D, num_bins=8)
    l2i = make_lidar2img(2)
    # centre pixel of a 1x1 grid is the principal point: points lie on the optical axis
    coords = pe.coords3d(l2i, (1, 1), IMG_HW)  # [B, V, 1, K, 3] in [0, 1]
    d = pe.depths
    front = coords[0, 0, 0]
    torch.testing.assert_close(front[:, 0], torch.full_like(d, 0.5), atol=1e-5, rtol=0)
    torch.testing.assert_close(front[:, 1], (d + 61.2) / 122.4, atol=1e-5, rtol=0)
    torch.testing.assert_close(front[:, 2], torch.full_like(d, 0.5), atol=1e-5, rtol=0)
    back = coords[0, 3, 0]  # view 3 faces backwards: y = -d
    torch.testing.assert_close(back[:, 1], (61.2 - d) / 122.4, atol=1e-5, rtol=0)
    # LID bins: increasing, starting at 1 m, below the range
    assert d[0].item() == pytest.approx(1.0) and (d.diff() > 0).all() and d[-1] < 61.2
    emb = pe(l2i, (6, 10), IMG_HW)
    assert emb.shape == (2, 6, 60, D)
    assert torch.isfinite(emb).all()
    for v in range(1, 6):
        assert (emb[0, 0] - emb[0, v]).abs().max() > 1e-3
    assert PositionEncoder(256, 64).mlp[0].in_features == 192
    assert PositionEncoder(256, 64).mlp[0].out_features == 1024


def test_latent_extractor_shapes_and_per_view_attention() -> None:
    torch.manual_seed(0)
    lat = LatentExtractor(D, **LATENT, num_heads=4, ffn_dims=64, dropout=0.0).eval()
    feats = torch.randn(2, 6, 60, D)
    l2i = make_lidar2img(2)
    tokens = lat(feats, (6, 10), l2i, IMG_HW)
    assert tokens.shape == (2, 12, D)
    assert len(lat.view_decoders) == 6 and lat.view_queries.shape == (6, 2, D)
    # view v's tokens (rows 2v, 2v+1) depend only on view v's features
    feats2 = feats.clone()
    feats2[:, 4] += 1.0
    tokens2 = lat(feats2, (6, 10), l2i, IMG_HW)
    torch.testing.assert_close(tokens2[:, :8], tokens[:, :8])
    torch.testing.assert_close(tokens2[:, 10:], tokens[:, 10:])
    # PETR: the position embedding enters the keys only, so zero image features read as
    # the same tokens whatever the camera geometry (values carry no position)
    zero = torch.zeros_like(feats)
    torch.testing.assert_close(lat(zero, (6, 10), l2i, IMG_HW), lat(zero, (6, 10), make_lidar2img(2) * 1.3, IMG_HW))
    assert not torch.allclose(tokens, lat(feats, (6, 10), make_lidar2img(2) * 1.3, IMG_HW))
    assert (tokens2[:, 8:10] - tokens[:, 8:10]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="LatentExtractor"):
        lat(torch.randn(2, 5, 60, D), (6, 10), l2i[:, :5], IMG_HW)


def test_latent_tokens_carry_the_image_at_init() -> None:
    """Queries are positional (content starts at zero), so even small image features set the
    tokens: std across samples ~ the token scale, not ~1 % of it (the constant-query design)."""
    torch.manual_seed(0)
    lat = LatentExtractor(D, **LATENT, num_heads=4, ffn_dims=64, dropout=0.0).eval()
    feats = 0.05 * torch.randn(8, 6, 60, D)  # image features far smaller than the position embedding
    tokens = lat(feats, (6, 10), make_lidar2img(8), IMG_HW)
    assert tokens.std(dim=0).mean() > 0.5
    actor = Actor(D, num_heads=4, ffn_dims=64, dropout=0.0, latent=dict(LATENT)).eval()
    wp = actor.waypoints(tokens)  # [B, n, D]
    assert wp.std(dim=0).mean() > 0.15  # the waypoint features still carry the image
    # ... and each step its own identity (content from the queries): with the content stream
    # from zero all six came out equal, std across the steps 0.000, measured 0.86 now
    assert wp.std(dim=1).mean() > 0.5


def test_actor_forward_shapes_cmd_selection_and_gradients() -> None:
    enc = ImageEncoder("small_cnn", D)
    actor = small_actor("inverse")
    feats, hw = enc(torch.randn(2, 6, 3, *IMG_HW))
    cmd = torch.eye(3)[[0, 2]]
    out = actor(feats, hw, make_lidar2img(2), IMG_HW, cmd)
    assert out["mu"].shape == (2, 6, 2)
    assert out["sigma"].shape == (2, 6)
    assert out["modes"].shape == (2, 3, 6, 2)
    assert out["wp"].shape == (2, 6, D)
    assert out["tokens"].shape == (2, 12, D)
    torch.testing.assert_close(out["mu"][0], out["modes"][0, 0])
    torch.testing.assert_close(out["mu"][1], out["modes"][1, 2])
    (out["mu"].sum() + out["sigma"].sum()).backward()
    for name in ("latent.view_queries", "waypoint_queries", "waypoint_attn.in_proj_weight"):
        assert dict(actor.named_parameters())[name].grad.abs().sum() > 0, name
    assert next(enc.backbone_parameters()).grad.abs().sum() > 0
    with pytest.raises(ValueError, match="cmd must be one-hot"):
        actor.plan(out["tokens"], torch.zeros(2, 4))


def _perturbed(actor: Actor, steps: list[int]) -> tuple[dict, dict]:
    torch.manual_seed(1)
    wp = torch.randn(2, 6, D)
    cmd = torch.eye(3)[[1, 2]]
    wp2 = wp.clone()
    wp2[:, steps] += torch.randn(2, len(steps), D)
    with torch.no_grad():
        return actor.plan_from_waypoints(wp, cmd), actor.plan_from_waypoints(wp2, cmd)


@pytest.mark.parametrize("i", [1, 3, 5])
def test_inverse_mask_step_i_ignores_earlier_steps(i: int) -> None:
    actor = small_actor("inverse")
    a, b = _perturbed(actor, list(range(i)))
    torch.testing.assert_close(a["mu"][:, i:], b["mu"][:, i:], atol=1e-6, rtol=0)
    torch.testing.assert_close(a["sigma"][:, i:], b["sigma"][:, i:], atol=1e-6, rtol=0)
    assert (a["mu"][:, :i] - b["mu"][:, :i]).abs().amax() > 1e-4
    # a perturbation of a later step does reach step i
    a2, b2 = _perturbed(actor, [5])
    assert (a2["mu"][:, 0] - b2["mu"][:, 0]).abs().max() > 1e-5


@pytest.mark.parametrize("i", [0, 2, 4])
def test_ar_mask_step_i_ignores_later_steps(i: int) -> None:
    actor = small_actor("ar")
    a, b = _perturbed(actor, list(range(i + 1, 6)))
    torch.testing.assert_close(a["mu"][:, : i + 1], b["mu"][:, : i + 1], atol=1e-6, rtol=0)
    assert (a["mu"][:, i + 1 :] - b["mu"][:, i + 1 :]).abs().amax() > 1e-4
    a2, b2 = _perturbed(actor, [0])
    assert (a2["mu"][:, 5] - b2["mu"][:, 5]).abs().max() > 1e-5


def test_none_mask_skips_waypoint_attn_and_set_mask_switches() -> None:
    actor = small_actor("none")
    wp = torch.randn(2, 6, D)
    assert actor.refine(wp) is wp
    a, b = _perturbed(actor, [2])
    changed = (a["mu"] - b["mu"]).abs().amax(dim=(0, 2))
    assert changed[2] > 1e-4
    assert torch.equal(changed[[0, 1, 3, 4, 5]], torch.zeros(5))
    actor.set_mask("inverse")
    assert actor.mask == "inverse" and not torch.equal(actor.refine(wp), wp)
    a, b = _perturbed(actor, [0])
    torch.testing.assert_close(a["mu"][:, 1:], b["mu"][:, 1:], atol=1e-6, rtol=0)
    actor.set_mask("none")
    assert actor.refine(wp) is wp


def test_sigma_clamped() -> None:
    actor = small_actor("none")
    tokens = torch.randn(2, 12, D)
    cmd = torch.eye(3)[[0, 1]]
    last = actor.stochastic_head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(100.0)
        assert torch.equal(actor.plan(tokens, cmd)["sigma"], torch.full((2, 6), 5.0))
        last.bias.fill_(-100.0)
        assert torch.equal(actor.plan(tokens, cmd)["sigma"], torch.full((2, 6), 0.2))
        last.bias.fill_(0.0)
        torch.testing.assert_close(actor.plan(tokens, cmd)["sigma"], torch.full((2, 6), math.log(2.0)))


def test_sigma_is_per_mode_and_picked_by_the_command() -> None:
    actor = small_actor("inverse")
    assert [l.out_features for l in actor.stochastic_head if isinstance(l, nn.Linear)] == [D, D, 3]
    last = actor.stochastic_head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.5, 1.5, 3.0]))  # one sigma per mode (right, left, straight)
        out = actor.plan(torch.randn(3, 12, D), torch.eye(3)[[2, 0, 1]])
    want = torch.nn.functional.softplus(torch.tensor([3.0, 0.5, 1.5]))[:, None].expand(3, 6)
    torch.testing.assert_close(out["sigma"], want)
    with torch.no_grad():  # each step its own sigma (the head runs on each waypoint feature)
        last.weight.normal_()
        sig = actor.plan(torch.randn(2, 12, D), torch.eye(3)[[0, 1]])["sigma"]
    assert sig.shape == (2, 6) and sig.std(dim=1).min() > 0


def test_deterministic_actor_has_no_sigma() -> None:
    actor = small_actor("none", stochastic=False)
    assert actor.stochastic_head is None and not actor.stochastic
    out = actor.plan(torch.randn(2, 12, D), torch.eye(3)[[0, 1]])
    assert "sigma" not in out and out["mu"].shape == (2, 6, 2)
    assert not any(k.startswith("stochastic_head") for k in actor.state_dict())


def test_waypoint_attention_exists_only_with_a_mask() -> None:
    actor = small_actor("none")
    assert actor.waypoint_attn is None and not any("waypoint_attn" in k for k in actor.state_dict())
    actor.set_mask("inverse")  # built fresh, trainable
    attn = actor.waypoint_attn
    assert attn is not None and all(p.requires_grad for p in attn.parameters())
    actor.set_mask("ar")  # same weights, other mask
    assert actor.waypoint_attn is attn and actor.attn_mask.equal(waypoint_mask("ar", 6))
    actor.set_mask("none")
    assert actor.waypoint_attn is None and actor.attn_mask is None
    frozen = small_actor("none").requires_grad_(False)
    frozen.set_mask("inverse")  # a frozen copy (PPO-lite's behaviour actor) gets a frozen attention
    assert not any(p.requires_grad for p in frozen.waypoint_attn.parameters())


def test_world_model_shapes_and_broadcast() -> None:
    torch.manual_seed(0)
    wm = LatentWorldModel(D, **SMALL).eval()
    tokens = torch.randn(2, 12, D)
    traj = torch.randn(2, 5, 6, 2)
    out = wm(tokens, traj)
    assert out.shape == (2, 5, 12, D)
    torch.testing.assert_close(out[1, 3], wm(tokens[1:2], traj[1:2, 3])[0], atol=1e-5, rtol=1e-5)
    assert wm(tokens, traj[:, 0]).shape == (2, 12, D)
    assert wm(tokens[:, None].expand(2, 5, 12, D), traj).shape == (2, 5, 12, D)
    assert wm.fuse[0].in_features == D + 12
    with pytest.raises(ValueError, match="traj must be"):
        wm(tokens, torch.randn(2, 5, 2))


def test_world_model_fits_fixed_batch() -> None:
    torch.manual_seed(0)
    wm = LatentWorldModel(D, **SMALL)
    tokens = torch.randn(4, 12, D)
    traj = torch.randn(4, 6, 2)
    target = torch.tanh(tokens.roll(1, dims=1)) + 0.3 * traj.flatten(1)[:, None, :1]
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss = ((wm(tokens, traj) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_residual_world_model_starts_as_the_copy_predictor_and_learns_a_small_change() -> None:
    """``residual=True`` (model.wm_residual): untrained, the prediction is the current tokens
    exactly (any trajectory, broadcast shapes too); the direct form's parameters and their draws
    are unchanged by the switch (the change map is built last); on a next frame that differs from
    this one by a small trajectory-dependent shift (privileged perception's regime), 30 Adam steps
    bring the residual form under a tenth of the copy predictor's error while the direct form stays
    above it."""
    torch.manual_seed(0)
    direct = LatentWorldModel(D, **SMALL)
    torch.manual_seed(0)
    residual = LatentWorldModel(D, **SMALL, residual=True)
    shared = dict(direct.named_parameters())
    assert {n for n, _ in residual.named_parameters()} - set(shared) == {"change.weight", "change.bias"}
    assert all(torch.equal(p, shared[n]) for n, p in residual.named_parameters() if n in shared)
    assert direct.change is None
    tokens, traj = torch.randn(4, 12, D), torch.randn(4, 6, 2)
    assert torch.equal(residual.eval()(tokens, traj), tokens)
    assert torch.equal(residual(tokens, torch.randn(4, 3, 6, 2)), tokens[:, None].expand(4, 3, 12, D))
    target = tokens + 0.01 * torch.tanh(traj.flatten(1)[:, None, :1])  # a small change, set by the plan
    copy_error = ((tokens - target) ** 2).mean().item()
    errors = {}
    for name, wm in (("direct", direct), ("residual", residual)):
        wm.train()
        opt = torch.optim.Adam(wm.parameters(), lr=1e-3)
        for _ in range(30):
            loss = ((wm(tokens, traj) - target) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        errors[name] = ((wm.eval()(tokens, traj) - target) ** 2).mean().item()
    assert errors["residual"] < 0.1 * copy_error < errors["direct"], (errors, copy_error)


def test_critic_shapes() -> None:
    torch.manual_seed(0)
    critic = Critic(D, **SMALL)
    assert critic(torch.randn(3, 12, D)).shape == (3,)
    v = critic(torch.randn(2, 6, 4, 12, D))
    assert v.shape == (2, 6, 4)
    assert torch.isfinite(v).all()
    assert critic.value_head[-1].out_features == 1


def test_paper_size_head_dims() -> None:
    actor = Actor(256, mask="inverse")
    assert actor.latent.view_queries.shape == (6, 6, 256)
    assert actor.latent.num_tokens == 36
    assert actor.planning_head[-1].out_features == 6
    assert [l.in_features for l in actor.stochastic_head if isinstance(l, nn.Linear)] == [256, 256, 256]
    assert actor.stochastic_head[-1].out_features == 3  # release waypoint_cov_head: one sigma per mode
    assert actor.latent.view_decoders[0][0].ffn[0].out_features == 1024
    assert actor.latent.view_decoders[0][0].cross_attn.num_heads == 8
    assert LatentWorldModel(256).fuse[0].in_features == 268
    assert len(Critic(256).decoder.layers) == 2
