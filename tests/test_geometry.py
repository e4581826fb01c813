"""coirl.geometry: corners, SAT overlaps (cross-checked with python-fcl), ego boxes, BEV look-ups, agent masks."""

from __future__ import annotations

import math

import torch

import numpy as np
import pytest

from coirl.geometry import (agent_mask, box_corners, box_sample_points, boxes_overlap, ego_boxes_from_plan, plan_headings,
                            points_in_bev, quads_overlap)
from coirl.rewards import RewardConfig, boxes_overlap_fcl, compute_rewards

PI2 = math.pi / 2


def _box(x, y, l, w, yaw):
    return torch.tensor([x, y, l, w, yaw], dtype=torch.float32)


def _one_agent_batch(agent_box: torch.Tensor, n: int = 6, drivable: torch.Tensor | None = None) -> dict:
    """One sample, the expert standing still at the origin, one agent static at ``agent_box``."""
    return {
        "ego_fut_trajs": torch.zeros(1, n, 2),
        "ego_fut_masks": torch.ones(1, n),
        "agent_fut_boxes": agent_box.view(1, 1, 1, 5).expand(1, 1, n, 5).clone(),
        "agent_fut_masks": torch.ones(1, 1, n),
        "agent_valid": torch.ones(1, 1, dtype=torch.bool),
        "agent_cls": torch.zeros(1, 1, dtype=torch.long),  # a vehicle
        "agent_eval_mask": torch.ones(1, 1, dtype=torch.bool),
        "drivable_bev": torch.ones(1, 200, 200, dtype=torch.bool) if drivable is None else drivable,
    }


def test_box_corners_values():
    c = box_corners(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(PI2), torch.tensor(4.0), torch.tensor(2.0))
    expected = torch.tensor([[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]])  # FL, RL, RR, FR of a +y heading box
    assert torch.allclose(c, expected, atol=1e-6)


def test_box_corners_numpy_and_torch_are_one_function():
    """numpy in, float64 numpy out; torch in, torch out of its dtype; the same corners, with broadcasting."""
    c = box_corners(1.0, 2.0, PI2, 4.0, 2.0)
    assert isinstance(c, np.ndarray) and c.dtype == np.float64 and c.shape == (4, 2)
    np.testing.assert_allclose(c, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)
    g = torch.Generator().manual_seed(0)
    boxes = _random_boxes(50, g, 10.0)
    x, y, l, w, yaw = boxes.unbind(-1)
    t64 = box_corners(x, y, yaw, l, w)
    assert t64.dtype == torch.float64 and t64.shape == (50, 4, 2)
    n64 = box_corners(x.numpy(), y.numpy(), yaw.numpy(), l.numpy(), w.numpy())
    np.testing.assert_allclose(t64.numpy(), n64, rtol=0, atol=1e-12)
    assert box_corners(x.float(), y.float(), yaw.float(), l.float(), w.float()).dtype == torch.float32
    # scalar sizes broadcast against [T] poses (the world's and sim's use)
    many = box_corners(x.numpy(), y.numpy(), yaw.numpy(), 4.084, 1.85)
    np.testing.assert_array_equal(many[7], box_corners(float(x[7]), float(y[7]), float(yaw[7]), 4.084, 1.85))
    # corner i's distance from the centre is half the diagonal
    np.testing.assert_allclose(np.hypot(*(many - np.stack([x.numpy(), y.numpy()], -1)[:, None]).transpose(2, 0, 1)),
                               0.5 * math.hypot(4.084, 1.85), atol=1e-12)


def test_quads_overlap_agrees_with_boxes_overlap_and_takes_a_margin():
    g = torch.Generator().manual_seed(7)
    a, b = _random_boxes(4000, g, 5.0), _random_boxes(4000, g, 5.0)
    qa = box_corners(*(a[:, k].numpy() for k in (0, 1, 4, 2, 3)))
    qb = box_corners(*(b[:, k].numpy() for k in (0, 1, 4, 2, 3)))
    quad = quads_overlap(qa, qb)
    assert 0.1 < quad.mean() < 0.5
    assert np.array_equal(quad, boxes_overlap(a, b, eps=0.0).numpy())
    unit = box_corners(0.0, 0.0, 0.0, 2.0, 2.0)
    right = box_corners(2.05, 0.0, 0.0, 2.0, 2.0)  # 5 cm gap
    assert not quads_overlap(unit, right) and quads_overlap(unit, right, margin=0.06)
    assert quads_overlap(unit, box_corners(2.0, 0.0, 0.0, 2.0, 2.0))  # touching overlaps


def test_agent_mask_sets():
    """metric: vehicles and humans of the evaluation set; vehicle_human: every vehicle and human; all: every agent;
    always only existing agents at steps with a box."""
    b = {"agent_valid": torch.tensor([[True, True, True, True, False]]),
         "agent_cls": torch.tensor([[0, 1, 2, 0, 0]]),  # car, pedestrian, cone, car (outside), padding
         "agent_eval_mask": torch.tensor([[True, True, True, False, True]]),
         "agent_fut_masks": torch.tensor([[[1.0, 0.0]] * 5])}
    assert agent_mask(b, "metric")[0, :, 0].tolist() == [True, True, False, False, False]
    assert agent_mask(b, "vehicle_human")[0, :, 0].tolist() == [True, True, False, True, False]
    assert agent_mask(b, "all")[0, :, 0].tolist() == [True, True, True, True, False]
    assert not agent_mask(b, "all")[..., 1].any()  # no box at step 2
    with pytest.raises(KeyError, match="agent_eval_mask"):
        agent_mask({k: v for k, v in b.items() if k != "agent_eval_mask"}, "metric")
    with pytest.raises(ValueError, match="vehicle_human"):
        agent_mask(b, "cars")


def test_overlap_head_on_gap_touching_rotated():
    a = _box(0, 0, 4, 2, PI2)  # spans y in [-2, 2]
    assert boxes_overlap(a, _box(0, 3.0, 4, 2, -PI2)).item()  # head-on, 1 m penetration
    assert not boxes_overlap(a, _box(0, 4.05, 4, 2, -PI2)).item()  # 5 cm gap
    assert boxes_overlap(a, _box(0, 4.0, 4, 2, -PI2)).item()  # exactly touching counts as overlap
    assert not boxes_overlap(a, _box(2.05, 0, 4, 2, PI2)).item()  # 5 cm lateral gap
    # a 45-degree square whose corner reaches 1.414 m from its centre
    sq = 1.0
    half_diag = math.sqrt(2) * sq / 2
    assert boxes_overlap(_box(0, 0, 2, 2, 0), _box(1 + half_diag - 0.01, 0, sq, sq, math.pi / 4)).item()
    assert not boxes_overlap(_box(0, 0, 2, 2, 0), _box(1 + half_diag + 0.01, 0, sq, sq, math.pi / 4)).item()
    # overlapping as axis-aligned boxes but separated once rotated (corner-to-corner diagonal case)
    assert not boxes_overlap(_box(0, 0, 2, 2, math.pi / 4), _box(1.45, 1.45, 2, 2, math.pi / 4)).item()
    assert boxes_overlap(_box(0, 0, 2, 2, 0), _box(1.45, 1.45, 2, 2, 0)).item()


def test_overlap_broadcasts():
    a = torch.stack([_box(0, 0, 4, 2, PI2), _box(10, 0, 4, 2, PI2)])[:, None]  # [2, 1, 5]
    b = torch.stack([_box(0, 1, 4, 2, 0), _box(10, 5, 4, 2, 0), _box(50, 0, 1, 1, 0)])[None]  # [1, 3, 5]
    out = boxes_overlap(a, b)
    assert out.shape == (2, 3)
    assert out.tolist() == [[True, False, False], [False, False, False]]


def _random_boxes(n: int, g: torch.Generator, span: float) -> torch.Tensor:
    u = lambda: torch.rand(n, generator=g, dtype=torch.float64)  # noqa: E731
    return torch.stack([u() * 2 * span - span, u() * 2 * span - span, u() * 5 + 0.3, u() * 2.5 + 0.3, u() * 2 * math.pi - math.pi], -1)


def _near_touching(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pairs placed at the touching distance along a random direction, then moved by +-[0.1 mm, 1 cm]."""
    a, b = _random_boxes(n, g, 20.0), _random_boxes(n, g, 20.0)
    th = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    u = torch.stack([th.cos(), th.sin()], -1)
    lo, hi = torch.zeros(n, dtype=torch.float64), torch.full((n,), 20.0, dtype=torch.float64)
    for _ in range(60):  # bisection on the (convex) Minkowski difference along u, float64
        mid = (lo + hi) / 2
        bb = b.clone()
        bb[:, :2] = a[:, :2] + mid[:, None] * u
        ov = boxes_overlap(a, bb, eps=0.0)
        lo, hi = torch.where(ov, mid, lo), torch.where(ov, hi, mid)
    mag = 1e-4 * 100.0 ** torch.rand(n, generator=g, dtype=torch.float64)
    sign = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0).double()
    b[:, :2] = a[:, :2] + (lo + sign * mag)[:, None] * u
    return a, b, sign < 0


def test_sat_matches_fcl_on_random_and_near_touching_pairs():
    g = torch.Generator().manual_seed(1234)
    a, b = _random_boxes(10_000, g, 5.0), _random_boxes(10_000, g, 5.0)
    sat, ref = boxes_overlap(a.float(), b.float()), boxes_overlap_fcl(a, b)
    assert 0.1 < sat.float().mean().item() < 0.5  # a real mix of answers
    assert (sat != ref).sum().item() == 0
    assert torch.equal(boxes_overlap(a.float(), b.float(), prefilter=False), sat)  # the dense (GPU) path

    a, b, truth = _near_touching(10_000, g)
    sat, ref = boxes_overlap(a.float(), b.float()), boxes_overlap_fcl(a, b)
    assert abs(truth.float().mean().item() - 0.5) < 0.05
    assert (ref != truth).sum().item() == 0  # fcl agrees with the construction
    assert (sat != ref).sum().item() == 0  # float32 SAT == fcl, gaps down to 0.1 mm
    assert (boxes_overlap(a.float(), b.float(), prefilter=False) != ref).sum().item() == 0

    # exactly touching axis-aligned pairs (representable coordinates): both say overlap
    ea = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0]] * 4, dtype=torch.float64)
    eb = torch.tensor([[4.0, 0.0, 4.0, 2.0, 0.0], [0.0, 2.0, 4.0, 2.0, 0.0], [3.0, 2.0, 2.0, 2.0, 0.0], [-3.0, 0.0, 2.0, 2.0, 0.0]], dtype=torch.float64)
    assert boxes_overlap(ea.float(), eb.float()).all()
    assert boxes_overlap_fcl(ea, eb).all()


def test_plan_headings_and_ego_boxes():
    disp = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.001, 0.0], [-1.0, 0.0]])
    yaw = plan_headings(disp)
    assert torch.allclose(yaw, torch.tensor([PI2, 0.0, 0.0, PI2, PI2, math.pi]), atol=1e-6)
    pos = disp.cumsum(0)
    boxes = ego_boxes_from_plan(pos, disp)
    assert boxes.shape == (6, 5)
    assert torch.allclose(boxes[1, :2], pos[1] + torch.tensor([0.5, 0.0]), atol=1e-6)  # offset along heading +x
    assert torch.allclose(boxes[0, :2], torch.tensor([0.0, 0.5]), atol=1e-6)
    assert torch.allclose(boxes[:, 2], torch.full((6,), 4.084)) and torch.allclose(boxes[:, 3], torch.full((6,), 1.85))
    flat = ego_boxes_from_plan(pos, disp, oriented=False)
    assert torch.allclose(flat[:, 4], torch.full((6,), PI2))
    assert torch.allclose(flat[:, :2], pos + torch.tensor([0.0, 0.5]), atol=1e-6)


def test_points_in_bev_convention_and_outside():
    bev = torch.zeros(2, 200, 200, dtype=torch.bool)
    bev[0, 99, 100] = True  # x in [0, 0.5), y in [0, 0.5)
    bev[1, 0, 0] = True  # x in [-50, -49.5), y in [49.5, 50)
    pts = torch.tensor([[[0.25, 0.25], [0.6, 0.25], [0.25, -0.1], [60.0, 0.0]], [[-49.9, 49.9], [-50.1, 49.9], [-49.9, 50.1], [0.0, 0.0]]])
    out = points_in_bev(pts, bev)
    assert out.tolist() == [[True, False, False, False], [True, False, False, False]]


def test_box_sample_points_count():
    pts = box_sample_points(_box(0, 0, 4, 2, 0)[None], per_edge=3)
    assert pts.shape == (1, 9, 2)
    assert torch.allclose(pts[0, -1], torch.zeros(2))
    assert torch.allclose(pts[0, 1], torch.tensor([0.0, 1.0]))  # midpoint of the front-left -> rear-left edge


def test_collision_reward_head_on_and_gap():
    cfg = RewardConfig(imitation=False, map=False, ignore_expert_collisions=False)
    # the plan drives 1 m/step forward; an oncoming static car ahead at y = 5.5
    plan = torch.tensor([0.0, 1.0]).expand(1, 1, 6, 2).clone()
    r = compute_rewards(plan, _one_agent_batch(_box(0, 5.5, 4.0, 1.8, -PI2)), cfg)["collision"][0, 0]
    # ego box front at y_t + 0.5 + 2.042; agent rear at 3.5: collides from step 1 (y=1: front 3.542)
    assert r.tolist() == [0.0] * 6
    # a car parked beside the path with a 5 cm lateral gap: ego half-width 0.925
    r = compute_rewards(plan, _one_agent_batch(_box(0.925 + 0.9 + 0.05, 3.0, 4.0, 1.8, PI2)), cfg)["collision"][0, 0]
    assert r.tolist() == [1.0] * 6
    r = compute_rewards(plan, _one_agent_batch(_box(0.925 + 0.9 - 0.05, 3.0, 4.0, 1.8, PI2)), cfg)["collision"][0, 0]
    assert r.min().item() == 0.0
    # rotated ego: driving diagonally (1, 1) per step, heading 45 degrees.  A small agent at (1.0, 3.3) lies
    # 1.63 m from the diagonal (> 0.925 + 0.28 half-diagonal): the oriented boxes miss it, while the unrotated
    # metric boxes at steps 1 and 2 (x in [t - 0.925, t + 0.925], y up to t + 2.542) reach it.
    diag = torch.tensor([1.0, 1.0]).expand(1, 1, 6, 2).clone()
    batch = _one_agent_batch(_box(1.0, 3.3, 0.4, 0.4, 0.0))
    oriented = compute_rewards(diag, batch, cfg)["collision"][0, 0]
    metric_cfg = RewardConfig(imitation=False, map=False, ignore_expert_collisions=False, collision_box="metric")
    metric = compute_rewards(diag, batch, metric_cfg)["collision"][0, 0]
    assert oriented.tolist() == [1.0] * 6
    assert metric.tolist() == [0.0, 0.0, 1.0, 1.0, 1.0, 1.0]


def test_map_term_penalises_box_half_off_road():
    drivable = torch.zeros(1, 200, 200, dtype=torch.bool)
    drivable[:, :, :100] = True  # only x < 0 is drivable
    cfg = RewardConfig(imitation=False, collision=False, ignore_expert_off_road=False)  # the expert straddles x = 0
    batch = _one_agent_batch(_box(40, 40, 1, 1, 0), drivable=drivable)
    left = torch.tensor([0.0, 0.0]).expand(1, 1, 6, 2).clone()
    left[..., 0, 0] = -3.0  # at x = -3 the whole box is on-road
    centre = torch.zeros(1, 1, 6, 2)  # the box straddles x = 0
    r_left = compute_rewards(left, batch, cfg)["map"][0, 0]
    r_centre = compute_rewards(centre, batch, cfg)["map"][0, 0]
    assert r_left.tolist() == [1.0] * 6
    # 9 sample points: x = -0.925 (3 points) on-road, x = 0 (3 points incl. centre) and x = +0.925 (3) off-road
    assert torch.allclose(r_centre, torch.full((6,), 3 / 9))
    strict_cfg = RewardConfig(imitation=False, collision=False, map_reduce="all", ignore_expert_off_road=False)
    strict = compute_rewards(centre, batch, strict_cfg)["map"][0, 0]
    assert strict.tolist() == [0.0] * 6


def test_map_term_exempts_steps_where_the_expert_is_off_road():
    drivable = torch.zeros(1, 200, 200, dtype=torch.bool)
    drivable[:, :, :100] = True  # only x < 0 is drivable
    batch = _one_agent_batch(_box(40, 40, 1, 1, 0), drivable=drivable)
    batch["ego_fut_trajs"][0, 0, 0] = -3.0  # the expert moves to x = -3 (on-road) at step 1 ...
    batch["ego_fut_trajs"][0, 3, 0] = 3.0  # ... and back to x = 0, straddling the edge, from step 4
    plan = torch.zeros(1, 1, 6, 2)  # the plan straddles x = 0 at every step: 3 of 9 points on-road
    for reduce, off in (("fraction", 3 / 9), ("all", 0.0)):
        on = compute_rewards(plan, batch, RewardConfig(imitation=False, collision=False, map_reduce=reduce))["map"][0, 0]
        assert torch.allclose(on, torch.tensor([off, off, off, 1.0, 1.0, 1.0]))
        cfg = RewardConfig(imitation=False, collision=False, map_reduce=reduce, ignore_expert_off_road=False)
        assert torch.allclose(compute_rewards(plan, batch, cfg)["map"][0, 0], torch.full((6,), off))
