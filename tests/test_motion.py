"""model.motion: the flat-ground matching of frames T-1 and T (coirl/model/motion.py)."""

from __future__ import annotations

import math

import pytest
import torch

from coirl.model.motion import PROJ_CACHE, GroundMotion
from tests.batch_factory import lidar2img_rig, make_batch
from tests.test_module import DEMO_LIKE, TINY, _compute_losses, tiny_module

W, H = 192, 112


def _texture(xy: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """A smooth world-fixed ground pattern ``[...]`` (sum of 24 plane waves, 1-5 m wavelengths)."""
    g = torch.Generator().manual_seed(seed)
    ang = 2 * math.pi * torch.rand(24, generator=g, dtype=torch.float64)
    k = 2 * math.pi / (1.0 + 4.0 * torch.rand(24, generator=g, dtype=torch.float64))
    phase = 2 * math.pi * torch.rand(24, generator=g, dtype=torch.float64)
    w = torch.stack([k * torch.cos(ang), k * torch.sin(ang)], dim=-1)  # [24, 2]
    return torch.sin(xy.double() @ w.T + phase).sum(-1) / 3.0


def _render(rig: torch.Tensor, pose: tuple[float, float, float]) -> torch.Tensor:
    """Images ``[V, 3, H, W]`` of the textured ground z = 0 (sky 0) seen from a lidar frame whose
    points p map to world points ``R(yaw)^T (p - t)``, ``pose = (tx, ty, yaw)``."""
    tx, ty, yaw = pose
    u, v = torch.meshgrid(torch.arange(W) + 0.5, torch.arange(H) + 0.5, indexing="xy")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).double().reshape(-1, 3)  # [HW, 3]
    out = []
    for m in rig.double():
        M, p = m[:3, :3], m[:3, 3]
        centre = -torch.linalg.solve(M, p)
        d = torch.linalg.solve(M, pix.T).T  # [HW, 3] ray directions (lidar frame)
        t = -centre[2] / d[:, 2]
        hit = centre[:2] + t[:, None] * d[:, :2]  # lidar-frame ground points
        c, s = math.cos(yaw), math.sin(yaw)
        rel = hit - torch.tensor([tx, ty], dtype=torch.float64)
        world = torch.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], dim=-1)
        val = torch.where((d[:, 2] < 0) & (t < 200), _texture(world), torch.zeros(()))
        out.append(val.reshape(H, W).float().expand(3, H, W))
    return torch.stack(out)


@pytest.mark.parametrize("d,yaw", [(1.5, 0.0), (4.0, 0.1), (7.25, -0.2)])
def test_ground_motion_recovers_the_ego_motion_between_frames(d, yaw):
    """Frame T-1 rendered from the pose where frame T's origin sits at
    ``d (-sin(yaw / 2), cos(yaw / 2))``, turned by ``yaw``: the hard argmin finds both."""
    rig = lidar2img_rig(W, H)[None]
    now = _render(rig[0], (0.0, 0.0, 0.0))
    past = _render(rig[0], (-d * math.sin(yaw / 2), d * math.cos(yaw / 2), yaw))
    gm = GroundMotion(ground_z=0.0)
    dist, theta = gm.estimate(now[None], past[None], rig)
    assert abs(dist.item() - d) <= 0.25
    assert theta.item() == pytest.approx(yaw, abs=1e-6)  # yaw lies on the candidate grid
    static = gm.estimate(now[None], now[None], rig)
    assert static[0].item() == 0.0 and static[1].item() == 0.0


def test_ground_motion_features_have_no_parameters_and_a_bounded_projection_cache():
    gm = GroundMotion()
    assert list(gm.parameters()) == [] and gm.state_dict() == {}  # nothing in checkpoints
    assert gm.out_dims == 5 * 41 + 4
    b = make_batch(B=3, H=H, W=W)
    img = b["img"].requires_grad_(True)
    f = gm(img, torch.randn_like(img), b["lidar2img"])
    assert f.shape == (3, gm.out_dims) and not f.requires_grad and torch.isfinite(f).all()
    z = f[:, :-4]
    torch.testing.assert_close(z.mean(1), torch.zeros(3), atol=1e-5, rtol=0)  # standardised per sample
    assert len(gm._proj_cache) == 2  # one rig: one projection per grid
    for k in range(PROJ_CACHE + 5):
        rig = b["lidar2img"].clone()
        rig[:, :, 0, 3] += 0.01 * (k + 1)
        gm.project(rig, "now", H, W)
    assert len(gm._proj_cache) == PROJ_CACHE


def test_motion_features_reach_both_actors_and_need_past_frames():
    m = tiny_module(**DEMO_LIKE)
    assert all(a.ego_embed[0].in_features == m.planner.motion.out_dims for a in m.actors.values())
    b = make_batch(B=2, H=H, W=W, past=1)
    parts, _, _ = _compute_losses(m, b, 0)
    sum(parts.values()).backward()
    assert all(p.grad is not None for a in m.actors.values() for p in a.ego_embed.parameters())
    frames = m.planner.encode_frames(b["img"], b["img_past"], b["lidar2img"])
    assert frames["motion"].shape == (2, m.planner.motion.out_dims)
    with pytest.raises(ValueError, match="lidar2img"):
        m.planner.encode_frames(b["img"], b["img_past"])
    with pytest.raises(ValueError, match="num_past_frames"):
        torch.manual_seed(0)
        from coirl.module import CoIRLModule

        CoIRLModule(**{**TINY, "motion": "ground"})
    with pytest.raises(ValueError, match="model.motion"):
        tiny_module(**{**DEMO_LIKE, "motion": "flow"})
