"""coirl/sim/benchmark.py: the closed-loop benchmark's means, bootstrap intervals and failure
taxonomy, on constructed per-scene values and scene records (no world, no simulation)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coirl.config import UserError
from coirl.sim.benchmark import (FAILURE_CLASSES, annotate_failures, benchmark, benchmark_runs, bootstrap_ci,
                                 collision_class, format_benchmark, metric_table, scene_failures, taxonomy)

# ----------------------------------------------------------------------------- means and intervals


def test_bootstrap_mean_is_exact_and_its_interval_holds_it():
    """The point estimate is the mean over seeds of the scene means (seeds of 5 and 3 scenes:
    not the pooled mean), inside its interval; the same call gives the same numbers."""
    v = [[0.1, 0.9, 0.4, 0.6, 0.5], [0.0, 0.3, 0.3]]
    mean, lo, hi = bootstrap_ci(v, n_boot=500)
    assert mean == pytest.approx((0.5 + 0.2) / 2, abs=1e-12)
    assert lo < mean < hi and 0.0 <= lo and hi <= 0.9
    assert bootstrap_ci(v, n_boot=500) == (mean, lo, hi)
    assert bootstrap_ci(v, n_boot=500, seed=1) != (mean, lo, hi)  # the RNG seed is used


def test_bootstrap_of_equal_values_has_zero_width():
    mean, lo, hi = bootstrap_ci([[0.7] * 6, [0.7] * 6], n_boot=300)
    assert lo == hi and mean == pytest.approx(0.7, abs=1e-12) and lo == pytest.approx(0.7, abs=1e-12)


def test_bootstrap_intervals_computed_by_hand():
    """One seed of scenes (0, 0, 0, 1): a resample's mean is k / 4 with k ~ Binomial(4, 1/4), so
    P(<= 1/2) = 0.949 and P(<= 3/4) = 0.996: the 95 % interval is [0, 0.75]. Two seeds of one
    scene each (0 and 1): only the seeds' resampling moves it, means 0, 0.5, 1 with 1/4, 1/2,
    1/4: [0, 1] (without resampling seeds it would be [0.5, 0.5])."""
    assert bootstrap_ci([[0, 0, 0, 1]], n_boot=20000) == (0.25, 0.0, 0.75)
    assert bootstrap_ci([[0.0], [1.0]], n_boot=20000) == (0.5, 0.0, 1.0)


def test_bootstrap_bad_input_is_an_error():
    for bad in ([], [[]], [[1.0], []]):
        with pytest.raises(ValueError, match="at least one"):
            bootstrap_ci(bad)
    with pytest.raises(ValueError, match="n_boot"):
        bootstrap_ci([[1.0]], n_boot=0)


def _metrics(pdms, **kw) -> dict:
    m = {"nc": 1.0, "dac": 1.0, "ep": 1.0, "ttc": 1.0, "comfort": 1.0, "pdms": pdms, "collision_events": [],
         "offroad": None}
    m.update(kw)
    return m


def test_metric_table_has_every_metric_with_its_mean():
    seeds = [{"a": _metrics(1.0, nc=1.0), "b": _metrics(0.0, nc=0.0)}, {"a": _metrics(0.5, nc=0.5), "b": _metrics(0.5)}]
    t = metric_table(seeds, n_boot=200)
    assert list(t) == ["nc", "dac", "ep", "ttc", "comfort", "pdms"]
    assert t["pdms"]["mean"] == pytest.approx(0.5) and t["nc"]["mean"] == pytest.approx((0.5 + 0.75) / 2)
    assert t["dac"] == {"mean": 1.0, "ci_low": 1.0, "ci_high": 1.0}
    assert t["pdms"]["ci_low"] < 0.5 < t["pdms"]["ci_high"]


# ----------------------------------------------------------------------------- taxonomy


def _event(step=20, category="vehicle.car", at_fault=True, heading=0.0, lon=4.0, lat=0.0, before_lon=12.0,
           before_lat=0.0, parked=False, width=1.9) -> dict:
    """A collision event as coirl.sim.metrics.collisions writes it."""
    return {"step": step, "time_s": step / 10, "agent": 3, "category": category, "ego_speed": 6.0,
            "from_behind": not at_fault, "at_fault": at_fault, "agent_speed": 2.0, "agent_width": width,
            "rel_lon_m": lon, "rel_lat_m": lat, "rel_heading_deg": heading, "before_step": step - 10,
            "before_lon_m": before_lon, "before_lat_m": before_lat, "before_heading_deg": heading,
            "agent_static": parked, "agent_parked": parked, "agent_tags": []}


def test_collision_classes_of_constructed_events():
    """Leader: same heading, ahead and in the ego's path 1 s before; a vehicle that was beside
    (cut in), crosses (90 deg) or comes the other way is the crossing / cut-in class;
    pedestrians; barriers and parked cars are static; not at fault: no class."""
    assert collision_class(_event()) == "collision_leader"
    assert collision_class(_event(heading=-25.0, before_lat=1.8)) == "collision_leader"  # 1.8 < (1.85 + 1.9) / 2
    assert collision_class(_event(heading=10.0, before_lat=3.0)) == "collision_crossing_or_cut_in"  # cut in
    assert collision_class(_event(heading=90.0)) == "collision_crossing_or_cut_in"
    assert collision_class(_event(heading=-166.0, lat=-1.3)) == "collision_crossing_or_cut_in"  # oncoming
    assert collision_class(_event(lon=-0.5, before_lon=-1.0, lat=1.9)) == "collision_crossing_or_cut_in"  # beside
    assert collision_class(_event(category="vehicle.bicycle", heading=5.0)) == "collision_leader"
    assert collision_class(_event(category="human.pedestrian.child", heading=90.0)) == "collision_pedestrian"
    assert collision_class(_event(category="movable_object.barrier")) == "collision_static"
    assert collision_class(_event(parked=True, heading=170.0)) == "collision_static"
    assert collision_class(_event(at_fault=False)) is None


def test_scene_failures_and_first_failure():
    """Every class a scene had, in FAILURE_CLASSES order, and the earliest by step; off-road on a
    curve when the route's |kappa| there is >= 0.005 1/m; stalled only without an at-fault
    collision (a rear-ended stopped ego is stalled)."""
    off = lambda step, kappa: {"step": step, "time_s": step / 10, "route_s": 50.0, "route_offset_m": 2.0,  # noqa: E731
                               "route_abs_kappa": kappa}
    m = _metrics(0.0, collision_events=[_event(step=30, category="movable_object.trafficcone"), _event(step=25)],
                 offroad=off(28, 0.012))
    assert scene_failures(m) == (["collision_leader", "collision_static", "offroad_curve"], "collision_leader")
    assert scene_failures(_metrics(0.0, offroad=off(12, 0.004))) == (["offroad_straight"], "offroad_straight")
    assert scene_failures(_metrics(0.6, ep=0.1, collision_events=[_event(at_fault=False)])) == (["stalled"], "stalled")
    assert scene_failures(_metrics(0.0, ep=0.1, collision_events=[_event(category="human.pedestrian.adult")])) == (
        ["collision_pedestrian"], "collision_pedestrian")
    assert scene_failures(_metrics(0.4, ep=0.2, offroad=off(40, 0.0))) == (["offroad_straight", "stalled"],
                                                                            "offroad_straight")
    assert scene_failures(_metrics(1.0, ep=0.3)) == ([], "none")
    assert scene_failures(_metrics(1.0, ep=0.3), stall_ep=0.5) == (["stalled"], "stalled")


def test_taxonomy_shares_over_scenes_and_seeds():
    """Seed 1: a leader collision, an off-road on a curve, a clean scene, a stalled one; seed 2:
    a pedestrian and three clean scenes. Shares per seed, then their mean."""
    off = {"step": 5, "time_s": 0.5, "route_s": 1.0, "route_offset_m": 2.0, "route_abs_kappa": 0.02}
    s1 = {"a": _metrics(0.0, collision_events=[_event()]), "b": _metrics(0.0, offroad=off), "c": _metrics(1.0),
          "d": _metrics(0.58, ep=0.0)}
    s2 = {"a": _metrics(0.0, collision_events=[_event(category="human.pedestrian.adult")]), "b": _metrics(1.0),
          "c": _metrics(1.0), "d": _metrics(1.0)}
    for s in (s1, s2):
        annotate_failures(s)
    t = taxonomy([s1, s2])
    assert t["share"] == {"collision_leader": 0.125, "collision_crossing_or_cut_in": 0.0, "collision_pedestrian": 0.125,
                          "collision_static": 0.0, "offroad_curve": 0.125, "offroad_straight": 0.0, "stalled": 0.125}
    assert t["first"]["none"] == pytest.approx((0.25 + 0.75) / 2) and sum(t["first"].values()) == pytest.approx(1.0)
    b = benchmark([s1, s2], n_boot=100)
    assert b["seeds"] == 2 and b["scenes"] == [4, 4] and b["taxonomy"] == t
    assert b["metrics"]["pdms"]["mean"] == pytest.approx(((0 + 0 + 1 + 0.58) / 4 + 0.75) / 2)
    text = format_benchmark(b)
    assert "2 seed(s) x 4 scene(s)" in text and all(c in text for c in FAILURE_CLASSES)
    assert "collision_leader                12.5 % ( 12.5 %)" in text


def test_benchmark_runs_reads_sim_summaries(tmp_path):
    """Several runs' summary.json (one per seed) combine into one benchmark; a summary without
    failures, or of other scenes, is refused naming the file."""
    per = []
    for i, pdms in enumerate((0.2, 0.6)):
        ps = {"scene-0001": _metrics(pdms), "scene-0002": _metrics(pdms / 2)}
        annotate_failures(ps)
        d = tmp_path / f"seed{i}"
        d.mkdir()
        (d / "summary.json").write_text(json.dumps({"per_scene": {k: {kk: vv for kk, vv in v.items()
                                                                       if kk != "collision_events"}
                                                                   for k, v in ps.items()}}))
        per.append(d)
    b = benchmark_runs(per, n_boot=100)
    assert b["metrics"]["pdms"]["mean"] == pytest.approx((0.15 + 0.45) / 2) and b["seeds"] == 2
    (tmp_path / "old.json").write_text(json.dumps({"per_scene": {"scene-0001": _metrics(0.1)}}))
    with pytest.raises(UserError, match="old.json.*no failures"):
        benchmark_runs([per[0], tmp_path / "old.json"])
    other = {"scene-0009": {**_metrics(0.1), "failures": [], "first_failure": "none"}}
    (tmp_path / "other.json").write_text(json.dumps({"per_scene": other}))
    with pytest.raises(UserError, match="other.json.*other scenes"):
        benchmark_runs([per[0], tmp_path / "other.json"])
