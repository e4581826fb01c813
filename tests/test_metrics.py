"""Planning metrics: the ST-P3 raster cell by cell, collisions, horizons, masking, DDP merge."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coirl.datamodules.schema import AGENT_OTHER, agent_group
from coirl.metrics import (
    PlanningMetrics,
    ego_footprint_cells,
    horizon_average,
    planning_errors,
    rasterize_agents,
    skimage_polygon,
)
from coirl.metrics.raster import agent_corner_pixels, fill_polygons

PI2 = math.pi / 2
PROTOCOLS = ("raster", "exact")


def _batch(expert: torch.Tensor, boxes: torch.Tensor, names: list[list[str]] | None = None) -> dict:
    """Batch from expert displacements ``[B, n, 2]`` and static agent boxes ``[B, A, 5]``."""
    b, n, _ = expert.shape
    a = boxes.shape[1]
    names = names or [["vehicle.car"] * a] * b
    cls = torch.tensor([[agent_group(x) for x in row] for row in names])
    return {
        "ego_fut_trajs": expert,
        "ego_fut_masks": torch.ones(b, n),
        "fut_valid_flag": torch.ones(b, dtype=torch.bool),
        "agent_fut_boxes": boxes[:, :, None].expand(b, a, n, 5).clone(),
        "agent_fut_masks": torch.ones(b, a, n),
        "agent_valid": torch.ones(b, a, dtype=torch.bool),
        "agent_cls": cls,
        "agent_eval_mask": cls != AGENT_OTHER,
    }


def _forward(b: int = 1, step: float = 1.0) -> torch.Tensor:
    out = torch.zeros(b, 6, 2)
    out[..., 1] = step
    return out


def test_skimage_polygon_reproduces_documented_example():
    # scikit-image's own docstring example for draw.polygon(r=[1, 2, 8], c=[1, 7, 4])
    rr, cc = skimage_polygon(np.array([1, 2, 8]), np.array([1, 7, 4]))
    assert rr.tolist() == [1, 2, 2, 2, 2, 2, 2, 3, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 6, 6, 7, 8]
    assert cc.tolist() == [1, 2, 3, 4, 5, 6, 7, 2, 3, 4, 5, 6, 3, 4, 5, 6, 3, 4, 5, 4, 5, 4, 4]
    rr, cc = skimage_polygon(np.array([1.0, 1.0, 4.0, 4.0]), np.array([1.0, 4.0, 4.0, 1.0]))
    assert len(rr) == 16  # integer vertices: edges and vertices are inside


def test_ego_footprint_cells():
    rr, cc = ego_footprint_cells()
    assert len(rr) == 32
    assert (rr.min(), rr.max(), cc.min(), cc.max()) == (97, 104, 98, 101)


def test_agent_raster_rounding_and_fill():
    box = np.array([[[[0.3, 2.2, 4.0, 2.0, PI2]]]])  # corners x in {-0.7, 1.3}, y in {0.2, 4.2}
    pix = agent_corner_pixels(box)[0, 0, 0]
    # columns: round(98.6) = 99, round(102.6) = 103; rows: round(91.6) = 92, round(99.6) = 100
    assert sorted({int(p[0]) for p in pix}) == [99, 103] and sorted({int(p[1]) for p in pix}) == [92, 100]
    occ = rasterize_agents(box, np.ones((1, 1, 1), dtype=bool))
    assert occ[0, 0, 92:101, 99:104].all() and occ.sum() == 9 * 5
    half = agent_corner_pixels(np.array([[0.0, 0.25, 0.5, 0.5, 0.0]]))  # 2x+100 = 100 +- 0.5: half-to-even
    assert sorted({int(p[0]) for p in half[0]}) == [100]  # 99.5 -> 100, 100.5 -> 100


def _row_spans(occ: np.ndarray) -> dict[int, tuple[int, int]]:
    """``{row: (first column, last column)}`` of a raster whose rows are contiguous."""
    rows: dict[int, list[int]] = {}
    for r, c in np.argwhere(occ):
        rows.setdefault(int(r), []).append(int(c))
    assert all(max(v) - min(v) + 1 == len(v) for v in rows.values())
    return {r: (min(v), max(v)) for r, v in rows.items()}


# Cells of cv2.fillPoly(np.zeros((200, 200)), [corners], 1) with opencv-python 4.7.0.72 (the version
# VAD, LAW and CoIRL-AD pin), hard-coded: opencv-python 4.8-4.10 fill extra edge cells of the same
# polygons (listed), so this fails if the fill rule drifts.
VAD_ERA_FILL = {
    # a 4.5 x 1.9 m car at (-1.27, -11.87), yaw 1.02: 47 cells; 4.10 adds 4
    "car": ([[98, 119], [93, 127], [97, 129], [101, 121]],
            {119: (98, 98), 120: (97, 100), 121: (97, 101), 122: (96, 100), 123: (95, 100), 124: (95, 99),
             125: (94, 99), 126: (94, 98), 127: (93, 98), 128: (95, 97), 129: (97, 97)},
            [(122, 101), (124, 100), (126, 99), (128, 98)]),
    # the same car at (49.3, 10.0), yaw 0.6, across the right border (OpenCV's clipLine): 26 cells; 4.10 adds 1
    "border": ([[201, 76], [194, 81], [196, 84], [203, 79]],
               {77: (199, 199), 78: (198, 199), 79: (196, 199), 80: (195, 199), 81: (194, 199), 82: (195, 198),
                83: (195, 197), 84: (196, 196)},
               [(78, 197)]),
}


@pytest.mark.parametrize("name", sorted(VAD_ERA_FILL))
def test_fill_rule_is_opencv_4_7(name):
    corners, spans, cells_4_10_adds = VAD_ERA_FILL[name]
    occ = fill_polygons(np.array([corners]), np.array([0]), 1)[0]
    assert _row_spans(occ) == spans
    assert all(occ[r, c] == 0 for r, c in cells_4_10_adds)


def test_fill_polygons_or_into_their_rasters_and_match_agent_boxes():
    car = np.array(VAD_ERA_FILL["car"][0])
    occ = fill_polygons(np.stack([car, car + [3, 0], car]), np.array([1, 1, 0]), 3)
    assert occ[2].sum() == 0 and occ[0].sum() == 47  # polygons land in their own raster only
    assert np.array_equal(occ[1], np.maximum(occ[0], np.roll(occ[0], 3, axis=1)))  # OR, not even-odd
    box = np.array([-1.27, -11.87, 4.5, 1.9, 1.02])
    assert agent_corner_pixels(box).tolist() == car.tolist()
    assert np.array_equal(rasterize_agents(box[None, None, None], np.ones((1, 1, 1), bool))[0, 0], occ[0])


def test_fill_polygons_degenerate_and_off_raster():
    # a single point is one cell; a horizontal segment is its line; a polygon off the raster draws nothing
    occ = fill_polygons(np.array([[[5, 7]] * 4, [[10, 3], [14, 3], [14, 3], [10, 3]], [[-9, -9], [-2, -9], [-2, -2], [-9, -2]]]),
                        np.arange(3), 3)
    assert np.argwhere(occ[0]).tolist() == [[7, 5]]
    assert np.argwhere(occ[1]).tolist() == [[3, c] for c in range(10, 15)]
    assert occ[2].sum() == 0
    with pytest.raises(ValueError, match="polygons"):
        fill_polygons(np.zeros((2, 4)), np.zeros(2), 1)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_lateral_overlap_collides(protocol):
    # the plan drives 1 m/step; a car parked ahead-right, y in [6, 10], x in [0.6, 2.4] overlaps the ego laterally
    batch = _batch(torch.zeros(1, 6, 2), torch.tensor([[[1.5, 8.0, 4.0, 1.8, PI2]]]))
    err = planning_errors(_forward(), batch, protocol)
    assert err["col"][0].tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    assert torch.allclose(err["l2"][0], torch.arange(1.0, 7.0))
    # shifted 2 m further right, no lateral overlap: no collision
    batch = _batch(torch.zeros(1, 6, 2), torch.tensor([[[3.5, 8.0, 4.0, 1.8, PI2]]]))
    assert planning_errors(_forward(), batch, protocol)["col"].sum().item() == 0.0


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_step_where_expert_collides_is_excluded(protocol):
    agent = torch.tensor([[[0.0, -3.0, 4.0, 1.8, PI2]]])  # a car touching the ego's rear at the origin
    plan = torch.zeros(1, 6, 2)
    plan[0, 0, 0] = 0.3  # stays (almost) where it is: collides at every step
    still = planning_errors(plan, _batch(torch.zeros(1, 6, 2), agent), protocol)
    assert still["col"][0].tolist() == [0.0] * 6  # the standing expert collides too
    away = torch.zeros(1, 6, 2)
    away[0, :, 0] = 5.0  # an expert that drives away sideways never collides
    moved = planning_errors(plan, _batch(away, agent), protocol)
    assert moved["col"][0].tolist() == [1.0] * 6


def test_horizon_average_stp3_vs_uniad():
    ramp = torch.arange(1.0, 7.0)[None]
    assert horizon_average(ramp, "stp3")[0].tolist() == [1.5, 2.5, 3.5]
    assert horizon_average(ramp, "uniad")[0].tolist() == [2.0, 4.0, 6.0]
    with pytest.raises(ValueError, match="averaging"):
        horizon_average(ramp, "vad")


@pytest.mark.parametrize("averaging", ["stp3", "uniad"])
def test_metric_values_and_l2xcol(averaging):
    batch = _batch(torch.zeros(1, 6, 2), torch.tensor([[[1.5, 8.0, 4.0, 1.8, PI2]]]))
    m = PlanningMetrics(protocol="raster", averaging=averaging, prefix="val/il/")
    m.update(_forward(), batch)
    out = m.compute()
    l2 = [1.5, 2.5, 3.5] if averaging == "stp3" else [2.0, 4.0, 6.0]
    col = [0.0, 25.0, 50.0] if averaging == "stp3" else [0.0, 100.0, 100.0]
    assert [out[f"val/il/L2_{k}s"].item() for k in (1, 2, 3)] == pytest.approx(l2)
    assert [out[f"val/il/Col_{k}s"].item() for k in (1, 2, 3)] == pytest.approx(col)
    assert out["val/il/L2_avg"].item() == pytest.approx(sum(l2) / 3)
    assert out["val/il/Col_avg"].item() == pytest.approx(sum(col) / 3)
    assert out["val/il/L2xCol"].item() == pytest.approx(sum(l2) / 3 * sum(col) / 3)
    assert out["val/il/count"].item() == 1


def test_fut_valid_masking():
    boxes = torch.tensor([[[1.5, 8.0, 4.0, 1.8, PI2]], [[40.0, 40.0, 1.0, 1.0, 0.0]]])
    batch = _batch(torch.zeros(2, 6, 2), boxes)
    pred = _forward(2)
    pred[1] = 10.0  # a huge error, in an invalid sample
    batch["fut_valid_flag"] = torch.tensor([True, False])
    m = PlanningMetrics()
    m.update(pred, batch)
    out = m.compute()
    assert out["count"].item() == 1
    assert out["L2_3s"].item() == pytest.approx(3.5)
    assert out["Col_3s"].item() == pytest.approx(50.0)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_category_filter(protocol):
    # the same box straight ahead, once a barrier (not evaluated), once a car
    box = torch.tensor([[[0.0, 5.0, 1.0, 1.0, 0.0]]])
    assert agent_group("movable_object.barrier") == AGENT_OTHER
    barrier = planning_errors(_forward(), _batch(torch.zeros(1, 6, 2), box, [["movable_object.barrier"]]), protocol)
    car = planning_errors(_forward(), _batch(torch.zeros(1, 6, 2), box, [["vehicle.car"]]), protocol)
    ped = planning_errors(_forward(), _batch(torch.zeros(1, 6, 2), box, [["human.pedestrian.adult"]]), protocol)
    assert barrier["col"].sum().item() == 0.0
    assert car["col"].sum().item() > 0 and torch.equal(car["col"], ped["col"])


def _random_eval_batch(g: torch.Generator, b: int, a: int = 20) -> tuple[torch.Tensor, dict]:
    expert = torch.stack([torch.randn(b, 6, generator=g) * 0.3, 1.0 + torch.rand(b, 6, generator=g) * 3], -1)
    boxes = torch.stack(
        [
            torch.rand(b, a, generator=g) * 12 - 6,
            torch.rand(b, a, generator=g) * 40 - 5,
            torch.rand(b, a, generator=g) * 4 + 0.5,
            torch.rand(b, a, generator=g) * 1.5 + 0.5,
            torch.rand(b, a, generator=g) * 2 * math.pi,
        ],
        -1,
    )
    batch = _batch(expert, boxes)
    batch["agent_fut_masks"] = (torch.rand(b, a, 6, generator=g) < 0.8).float()
    batch["fut_valid_flag"] = torch.rand(b, generator=g) < 0.8
    pred = expert + torch.randn(b, 6, 2, generator=g) * 0.5
    return pred, batch


def test_ddp_style_merge_equals_whole_batch():
    g = torch.Generator().manual_seed(3)
    pred, batch = _random_eval_batch(g, 8)
    whole = PlanningMetrics()
    whole.update(pred, batch)
    halves = [PlanningMetrics(), PlanningMetrics()]
    for i, part in enumerate((slice(0, 4), slice(4, 8))):
        halves[i].update(pred[part], {k: v[part] for k, v in batch.items()})
    for name in ("l2_sum", "col_sum", "count"):  # the sum reduction DDP applies
        assert torch.allclose(getattr(halves[0], name) + getattr(halves[1], name), getattr(whole, name))
    halves[0].merge_state(halves[1])
    merged, ref = halves[0].compute(), whole.compute()
    assert set(ref) == set(merged)
    assert all(torch.allclose(merged[k], ref[k]) for k in ref)
    assert ref["Col_avg"].item() > 0  # the random scene really has collisions


def test_raster_and_exact_mostly_agree():
    g = torch.Generator().manual_seed(11)
    pred, batch = _random_eval_batch(g, 64)
    raster = planning_errors(pred, batch, "raster")["col"]
    exact = planning_errors(pred, batch, "exact")["col"]
    assert raster.sum().item() > 20  # collision-dense
    agree = (raster == exact).float().mean().item()
    assert 0.85 < agree <= 1.0


def test_bad_inputs():
    with pytest.raises(ValueError, match="protocol"):
        PlanningMetrics(protocol="polygon")
    batch = _batch(torch.zeros(1, 6, 2), torch.zeros(1, 1, 5))
    with pytest.raises(ValueError, match="pred"):
        planning_errors(torch.zeros(1, 5, 2), batch)
    del batch["agent_eval_mask"]
    with pytest.raises(KeyError, match="agent_eval_mask"):
        planning_errors(torch.zeros(1, 6, 2), batch)


def test_step_pair_metrics_split_the_horizon():
    """L2 and Col per step pair (1-2, 3-4, 5-6): the per-step means averaged two by two."""
    from coirl.metrics import PlanningMetrics

    m = PlanningMetrics(prefix="x/")
    l2 = torch.tensor([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [0.3, 0.4, 0.5, 0.6, 0.7, 0.8]])
    col = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    err = {"l2": l2, "col": col, "valid": torch.tensor([True, True])}
    m.update(torch.zeros(2, 6, 2), {}, errors=err)
    out = m.compute()
    assert out["x/L2_steps12"].item() == pytest.approx(0.25) and out["x/L2_steps56"].item() == pytest.approx(0.65)
    assert out["x/Col_steps12"].item() == 0.0 and out["x/Col_steps34"].item() == pytest.approx(25.0)
    assert out["x/Col_steps56"].item() == pytest.approx(75.0)
