"""``coirl sim --decouple`` (coirl/sim/decouple.py, docs/closed_loop.md "Diagnostics: decoupled
speed and steering"): the plan's path at the log's speed, the plan's speed on the log's path.

The geometry on constructed values (an L-shaped plan, a curved route), then the tiny world's
closed loop: the tracked expert is unchanged by either mode, constant velocity stays on the
route with the log's path and keeps the expert's progress with the log's speed; the option's
record and its error.
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from coirl.config import UserError
from coirl.datamodules.synth.frames import centre_from_rear, lidar_xy, plan_to_global, rear_from_centre
from coirl.datamodules.synth.world import Path as RoutePath
from coirl.sim.command import ego_arclength, path_arclength
from coirl.sim.decouple import (cumulative_lengths, lateral_from_log, log_arclengths, log_path, positions,
                                resample_path, speed_from_log)
from coirl.sim.loop import expert_plan, expert_rear_state, run_scene
from coirl.sim.metrics import scene_metrics
from coirl.sim.planners import cv_planner, expert_planner
from tests.test_sim import _error, _sim, sim_world  # noqa: F401  (sim_world: the module's fixture)

torch.set_num_threads(1)

# an L: 4 m ahead (+y), then 8 m to the right (+x), 2 m a step
L_PLAN = np.array([[0.0, 2.0], [0.0, 2.0], [2.0, 0.0], [2.0, 0.0], [2.0, 0.0], [2.0, 0.0]])


def _dist_to_polyline(p: np.ndarray, poly: np.ndarray) -> float:
    """Distance (m) of the point ``p [2]`` to the polyline ``poly [J, 2]``."""
    a, ab = poly[:-1], np.diff(poly, axis=0)
    u = np.clip(((p - a) * ab).sum(1) / np.maximum((ab ** 2).sum(1), 1e-12), 0.0, 1.0)
    return float(np.sqrt((((a + u[:, None] * ab) - p) ** 2).sum(1)).min())


def test_speed_from_log_places_the_plans_path_at_the_logs_arclengths():
    """By hand: the L's corner is at 4 m, its end at 12 m; 5.5 m is 1.5 m along its second leg and
    15 m is 3 m past its end along the last segment (+x). The plan's own arc lengths give the plan
    back; a plan of no length goes straight ahead (+y); a stop at the plan's end (a zero step)
    continues along the last step that moved."""
    got = positions(speed_from_log(L_PLAN, np.array([1.0, 3.0, 5.5, 8.0, 11.0, 15.0])))[1:]
    want = np.array([[0.0, 1.0], [0.0, 3.0], [1.5, 4.0], [4.0, 4.0], [7.0, 4.0], [11.0, 4.0]])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(speed_from_log(L_PLAN, cumulative_lengths(positions(L_PLAN))[1:]), L_PLAN, atol=1e-12)
    np.testing.assert_allclose(positions(speed_from_log(np.zeros((6, 2)), np.arange(1.0, 7.0)))[1:],
                               np.stack([np.zeros(6), np.arange(1.0, 7.0)], 1), rtol=0, atol=1e-12)
    stop = np.array([[0.0, 2.0], [2.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(resample_path(positions(stop), [1.0, 3.0, 5.0]), [[0.0, 1.0], [1.0, 2.0], [3.0, 2.0]],
                               rtol=0, atol=1e-12)


def _arc_scene(radius: float = 20.0, length_m: float = 60.0) -> SimpleNamespace:
    """A scene of only a route: a left arc of ``radius`` m from the origin, heading +x."""
    phi = np.linspace(0.0, length_m / radius, 400)
    return SimpleNamespace(route=RoutePath(np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi))], 1)))


def _route_lidar_polyline(scene) -> np.ndarray:
    """The lidar positions ``[J, 2]`` (global) of a car on the route's samples, heading along it."""
    r = scene.route
    return np.stack([lidar_xy(*rear_from_centre(x, y, a), a) for (x, y), a in zip(r.xy, r.yaw)])


def test_lateral_from_log_places_the_plans_arclengths_on_the_route():
    """An ego 1 m left of a 20 m arc and turned 5 degrees out of it, with a straight plan (4 m a
    step, 0.3 m to the right): the decoupled points lie on the route's lidar polyline (< 1e-6 m),
    at the plan's cumulative arc lengths along it from the ego's projection (< 1e-3 m); the plan
    itself runs off the route. Past a short route's end the points go straight on along it."""
    scene = _arc_scene()
    x, y, yaw = (float(v) for v in scene.route.pose(10.0))
    pose = np.array([x - math.sin(yaw), y + math.cos(yaw), yaw + math.radians(5.0)])
    plan = np.tile([0.3, 4.0], (6, 1))
    got = plan_to_global(lateral_from_log(plan, log_path(scene, pose)), tuple(pose))  # [7, 2], row 0 the lidar
    poly = _route_lidar_polyline(scene)
    assert max(_dist_to_polyline(p, poly) for p in got[1:]) < 1e-6
    assert min(_dist_to_polyline(p, poly) for p in plan_to_global(plan, tuple(pose))[1:]) > 0.4  # 0.50-11.2 m
    poly_s = cumulative_lengths(poly)
    cx, cy, cyaw = (float(v) for v in scene.route.pose(ego_arclength(scene, pose)))
    start = lidar_xy(*rear_from_centre(cx, cy, cyaw), cyaw)  # the ego's projection onto the route, as a lidar
    along = path_arclength(poly, poly_s, got[1:]) - path_arclength(poly, poly_s, start[None])[0]
    np.testing.assert_allclose(along, cumulative_lengths(positions(plan))[1:], rtol=0, atol=1e-3)
    short = SimpleNamespace(route=RoutePath(np.array([[0.0, 0.0], [10.0, 0.0]])))  # 10 m along +x
    # rear axle at the origin (box centre 1.44 m along the route), and past the route's end turned 10 degrees
    for ego in (np.zeros(3), np.array([12.0, 0.0, math.radians(10.0)])):
        pts = plan_to_global(lateral_from_log(np.tile([0.0, 4.0], (6, 1)), log_path(short, ego)), tuple(ego))
        np.testing.assert_allclose(pts[1:, 1], 0.0, atol=1e-9)  # on the route's line, also past its end
        np.testing.assert_allclose(np.diff(pts[1:, 0]), 4.0, atol=1e-9)


def test_log_arclengths_at_the_logged_pose_are_the_experts_progress(sim_world):
    """On the expert's logged pose the log's arc lengths are its progress along the route 0.5..3 s
    later (within 1 um of the projection), about the arc lengths of the expert's own plan (its
    chords: within 3 cm)."""
    _, scenes = sim_world
    sc = scenes["scene-0004"]
    for t in (10, 15):  # t + 30 within the log (46 steps)
        pose = expert_rear_state(sc, t)
        got = log_arclengths(sc, pose, t)
        np.testing.assert_allclose(got, sc.expert.s[t + 5:t + 31:5] - sc.expert.s[t], rtol=0, atol=1e-6)
        np.testing.assert_allclose(got, cumulative_lengths(positions(expert_plan(sc, pose, t)))[1:], rtol=0, atol=0.03)


def _route_offset(run) -> float:
    """The largest distance (m) of the ego box centre from the route over the closed loop."""
    sc, out = run.scene, 0.0
    for t in range(run.t0, run.t_end + 1):
        c = centre_from_rear(*run.ego[t, :3])
        x, y, _ = sc.route.pose(ego_arclength(sc, run.ego[t]))
        out = max(out, math.dist(c, (float(x), float(y))))
    return out


def _progress_gap(run) -> np.ndarray:
    """The ego box centre's arc length along the route less the logged expert's, per step ``[T]``."""
    sc = run.scene
    return np.array([ego_arclength(sc, run.ego[t]) - sc.expert.s[t] for t in range(run.t0, run.t_end + 1)])


def test_decoupled_closed_loop_on_the_tiny_world(sim_world):
    """On all 8 scenes (measured on the tiny world, log agents): the tracked expert with either mode
    stays within 1 cm of its plain run (0.3 cm measured: its plan is the log); constant velocity
    with ``lateral_from_log`` keeps its box centre within 0.1 m of the route (0.07 m) and the drivable
    area on every scene, its recorded plans on the route, where plain constant velocity strays 2 m or
    more (2.7-11.6 m) and leaves the road in 6 scenes; with ``speed_from_log`` its progress along the
    route is never more than 0.15 m ahead of the log's (0.09 m) nor 2 m behind (1.6 m), where plain
    constant velocity runs ahead of it by more than 0.15 m (0.19-21.6 m) in every scene."""
    _, scenes = sim_world
    cv_off, cv_ahead = 0, 0
    for name, sc in scenes.items():
        base = run_scene(sc, expert_planner(tracked=True))
        for mode in ("speed_from_log", "lateral_from_log"):
            run = run_scene(sc, expert_planner(tracked=True), decouple=mode)
            assert run.decouple == mode
            dev = max(math.dist(run.ego[t, :2], base.ego[t, :2]) for t in range(run.t0, run.t_end + 1))
            assert dev < 0.01, (name, mode, dev)
        plain = run_scene(sc, cv_planner())
        assert _route_offset(plain) > 2.0, name
        cv_off += scene_metrics(plain)["dac"] == 0.0
        lat = run_scene(sc, cv_planner(), decouple="lateral_from_log")
        assert _route_offset(lat) < 0.1 and scene_metrics(lat)["dac"] == 1.0, name
        poly = _route_lidar_polyline(sc)
        assert max(_dist_to_polyline(p, poly) for _, _, pts in lat.plans for p in pts[1:]) < 1e-3, name
        gap = _progress_gap(run_scene(sc, cv_planner(), decouple="speed_from_log"))
        assert -2.0 < gap.min() and gap.max() < 0.15, (name, gap.min(), gap.max())
        cv_ahead += _progress_gap(plain).max() > 0.15
    assert (cv_off, cv_ahead) == (6, 8)


def test_decouple_option_is_recorded_and_bogus_is_one_clear_error(tiny_world, tmp_path, capsys):
    """``--decouple lateral_from_log`` is in the table's title, summary.json and the scene's JSON;
    ``--decouple bogus`` (and ``run_scene(decouple=...)``) is one clear error naming the option."""
    out = tmp_path / "lat"
    _sim(tiny_world, "--planner", "cv", "--scenes", "scene-0002", "--decouple", "lateral_from_log", "--no-gif",
         "--out", str(out))
    assert "command route_frame, decouple lateral_from_log, 1 scene(s)" in capsys.readouterr().out
    assert json.loads((out / "summary.json").read_text())["decouple"] == "lateral_from_log"
    assert json.loads((out / "scene-0002.json").read_text())["decouple"] == "lateral_from_log"
    msg = _error(capsys, "--decouple", "bogus", "--planner", "cv")
    assert "--decouple" in msg and "speed_from_log" in msg
    with pytest.raises(UserError, match="--decouple 'bogus'"):
        run_scene(None, cv_planner(), decouple="bogus")


def test_recovery_after_an_offset_start_is_measured_from_the_route(sim_world):
    """``scene_metrics``'s ``route_offsets_m`` / ``steered_back`` (the start-offset diagnostic): a
    start 0.75 m left and 4 degrees counter-clockwise puts the box centre 0.75 + 1.444 sin 4 deg
    = 0.851 m left of the route (the route is the expert's box centre path, so the logged start is
    on it); the tracked expert steers back (3 s in, at most half the offset); constant velocity
    held straight does not on a scene where it drifts; a logged start has no verdict (None)."""
    from coirl.sim.metrics import RECOVERY_TIMES_S

    _, scenes = sim_world
    scene = next(iter(scenes.values()))
    off = run_scene(scene, expert_planner(tracked=True), start_offset=(0.75, math.radians(4.0)))
    m = scene_metrics(off)
    assert len(m["route_offsets_m"]) == len(RECOVERY_TIMES_S)
    assert m["route_offsets_m"][0] == pytest.approx(0.75 + 1.444 * math.sin(math.radians(4.0)), abs=0.01)
    assert abs(m["route_offsets_m"][-1]) <= 0.5 * abs(m["route_offsets_m"][0]) and m["steered_back"] is True
    right = scene_metrics(run_scene(scene, expert_planner(tracked=True), start_offset=(-0.75, math.radians(-4.0))))
    assert right["route_offsets_m"][0] == pytest.approx(-m["route_offsets_m"][0], abs=0.02)  # right is negative
    logged = scene_metrics(run_scene(scene, expert_planner(tracked=True)))
    assert abs(logged["route_offsets_m"][0]) < 1e-6 and logged["steered_back"] is None
    held = [scene_metrics(run_scene(s, cv_planner(), start_offset=(0.75, math.radians(4.0)))) for s in scenes.values()]
    assert any(h["steered_back"] is False for h in held)  # running on straight, 4 degrees off, it drifts away
