"""Top-level synthetic-world generator: :func:`synthesize`.

Per scene: plan (location, ego maneuver, curves, long-tail events) ->
road network (:mod:`world`) -> agents (:func:`spawn`) -> priority-ordered
simulation with the expert (:mod:`traffic`, :mod:`expert`) -> verification ->
keyframe annotations + camera JPEGs + LIDAR_TOP placeholders.  Scenes run in
a process pool; the main process writes the nuScenes tables, map expansions
and splits, all into a temporary dataroot renamed onto ``out`` at the end.
A preset with a ``recovery`` entry also writes recovery clips of its train
scenes (:mod:`coirl.datamodules.synth.recovery`), after all scenes.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path as FsPath

import cv2
import numpy as np
from pyquaternion import Quaternion

from coirl.datamodules.synth.expert import ExpertError, ego_mover, kinematics_ok, lane_change_path, verify_expert
from coirl.datamodules.synth.frames import global_to_lidar, lidar_xy, rear_from_centre
from coirl.datamodules.synth.render_setup import JPEG_QUALITY, frame_boxes, scene_renderer
from coirl.datamodules.synth.rig import LIDAR_ROTATION, LIDAR_TRANSLATION, camera_rig
from coirl.datamodules.synth.traffic import (DT, KEYFRAME_US, SCENE_SLOT_US, SIZES, STEPS_PER_KEYFRAME, Mover, Traj,
                                             drive, simulate)
from coirl.datamodules.synth.world import (
    CITIES, MANEUVER_EXIT, World, Path as WPath, add_world_to_map, build_world, city_of, world_ok)
from coirl.datamodules.synth.writer import (
    CAMERA_CHANNELS, LIDAR_CHANNEL, LOCATIONS, TABLES, MapBuilder, NuScenesWriter, replace_dir,
    write_map_expansion)
from coirl.geometry import EGO_LENGTH, EGO_WIDTH, box_corners, quads_overlap

# Bumped whenever the generator's output changes for the same preset and seed; written to
# synth_meta.json, and a dataroot holding an older world is re-synthesised by the DataModule.
# v2: the road class sets lanes, markings and speed limit, the ego starts at its road's limit,
# the route / curve / class mix is planned per preset.
# v3: a coarse ground texture (cameras.ground_texture), so the ground visibly moves between frames.
WORLD_VERSION = 3
ROUTES = ("left", "right", "straight")
# The planned route cycle: turns twice as often as straight routes (straight routes still hold
# S-curves), so that with 9.5 s scenes every command covers >= 15 % of the keyframes.
ROUTE_CYCLE = ("right", "left", "straight", "right", "left")
EVENTS = ("ped_step_out", "cut_in", "hard_brake", "stalled")
ANNOTATION_RANGE = 60.0  # m around the ego

PRESETS: dict[str, dict] = {
    # more, shorter scenes (13.5 s each): more roads, classes and junction approaches per
    # keyframe, and a validation split of 14 scenes (v1: 32 scenes x 40 keyframes, 8 val scenes)
    "demo": {"scenes": 56, "keyframes": 28, "image_size": (400, 224), "val_fraction": 0.25,
             "event_rates": {"ped_step_out": 0.12, "cut_in": 0.12, "hard_brake": 0.12, "stalled": 0.08}},
    "bench": {"scenes": 280, "keyframes": 28, "image_size": (400, 224), "val_fraction": 0.25,
              "event_rates": {"ped_step_out": 0.12, "cut_in": 0.12, "hard_brake": 0.12, "stalled": 0.08}},
}
# The demo world with recovery clips (issue 31 item 3, :mod:`coirl.datamodules.synth.recovery`): its
# scenes, splits and val / test keyframes are the demo world's, bit for bit; each train scene adds 3
# clips of 9 keyframes that start 0.3-1.2 m and 0-6 degrees off the expert's pose and drive back.
PRESETS["demo_recovery"] = {**PRESETS["demo"], "recovery": {"clips_per_scene": 3, "keyframes": 9,
                                                            "lateral_m": (0.3, 1.2), "yaw_deg": (0.0, 6.0),
                                                            "first_keyframe": 2, "attempts": 4}}


@dataclass
class ScenePlan:
    """What one scene will be (drawn by :func:`plan_scenes`)."""

    index: int
    name: str
    location: str
    route: str
    curve_in: float
    curve_out: float
    events: list[str]
    seed: int
    keyframes: int
    image_size: tuple[int, int]
    slot: int  # index among the location's scenes (map placement)
    timestamp0: int = 0
    road_class: int = 0  # index into the city's speed_limits (sets lanes, markings and limit)
    extra: dict = field(default_factory=dict)


def plan_scenes(preset: str = "demo", seed: int = 0, scenes: int | None = None,
                keyframes: int | None = None, image_size: tuple[int, int] | None = None,
                event_rates: dict | None = None) -> list[ScenePlan]:
    """Scene plans: locations round-robin, maneuvers balanced per location, curves that
    reinforce the maneuver (left routes get left curves, ...), events at the preset rates."""
    if preset not in PRESETS:
        raise ValueError(f"preset: {preset!r} is not one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]
    n = cfg["scenes"] if scenes is None else int(scenes)
    if n < 1:
        raise ValueError(f"scenes: must be >= 1, got {n}")
    kf = cfg["keyframes"] if keyframes is None else int(keyframes)
    if kf < 2:
        raise ValueError(f"keyframes: must be >= 2, got {kf}")
    size = tuple(cfg["image_size"] if image_size is None else image_size)
    if len(size) != 2 or min(size) < 16:
        raise ValueError(f"image_size: need (width, height) >= 16, got {size}")
    rates = dict(cfg["event_rates"], **(event_rates or {}))
    unknown = set(rates) - set(EVENTS)
    if unknown:
        raise ValueError(f"event_rates: unknown events {sorted(unknown)}; known {EVENTS}")
    rng = np.random.default_rng([seed, 7919])
    plans = []
    # The mix is planned, not drawn scene by scene, so every seed gets the same shares: routes
    # and road classes round-robin per location, curve signs and curve presence in fixed
    # patterns per route (the seed only moves the magnitudes, the events and the agents).
    per_route: dict[str, int] = {r: 0 for r in ROUTES}
    for i in range(n):
        loc = LOCATIONS[i % len(LOCATIONS)]
        slot = i // len(LOCATIONS)
        route = ROUTE_CYCLE[(slot + i % len(LOCATIONS)) % len(ROUTE_CYCLE)]
        j = per_route[route]
        per_route[route] += 1
        sign = {"left": 1.0, "right": -1.0, "straight": 0.0}[route]
        if route == "straight":  # S-curves: both turn commands, straight through the junction
            first = 1.0 if j % 2 == 0 else -1.0
            cin = first * float(rng.uniform(0.7, 1.1))
            cout = -first * float(rng.uniform(0.7, 1.1)) if j % 10 < 7 else 0.0
        else:
            cin = sign * float(rng.uniform(0.6, 1.0)) if j % 4 != 3 else 0.0
            cout = sign * float(rng.uniform(0.9, 1.4))
        n_classes = len(CITIES[loc].speed_limits)
        road_class = (slot + j) % n_classes
        events = [e for e in EVENTS if rng.random() < rates.get(e, 0.0)]
        plans.append(ScenePlan(i, f"scene-{i + 1:04d}", loc, route, cin, cout, events,
                               int(rng.integers(2 ** 31)), kf, size, slot,
                               timestamp0=1_533_000_000_000_000 + i * SCENE_SLOT_US, road_class=road_class))
    return plans


# ----------------------------------------------------------------------------- agents


def _category(rng) -> str:
    r = rng.random()
    return "vehicle.car" if r < 0.8 else "vehicle.truck" if r < 0.92 else "vehicle.bus.rigid"


class _Spawner:
    """Places movers without initial overlaps."""

    def __init__(self):
        self.boxes: list[np.ndarray] = []

    def free(self, x, y, yaw, L, W, margin_l=4.0, margin_w=0.4) -> bool:
        b = box_corners(x, y, yaw, L + margin_l, W + margin_w)
        return not any(bool(quads_overlap(b, o)) for o in self.boxes)

    def take(self, x, y, yaw, L, W) -> None:
        self.boxes.append(box_corners(x, y, yaw, L, W))


def spawn(rng: np.random.Generator, world: World, plan: ScenePlan, ego: Mover, s_entry: float,
          ego_lane: int, n_steps: int) -> tuple[list[Mover], list[Mover], list[Mover], list[str]]:
    """Agents around the ego: (pedestrians + statics, high-priority vehicles, low-priority vehicles,
    events actually placed)."""
    st = world.style
    w, W, h = st.lane_width, world.width, world.h
    n_lanes = world.arms["S"].n_out
    ks = -1.0 if st.lht else 1.0  # outward-frame side of the ego's kerb on the S arm
    sp = _Spawner()
    ex, ey, eyaw = ego.path.pose(ego.s0)
    sp.take(ex, ey, eyaw, EGO_LENGTH + 6.0, EGO_WIDTH + 0.6)
    peds: list[Mover] = []
    statics: list[Mover] = []
    high: list[tuple[float, Mover]] = []
    low: list[tuple[float, Mover]] = []
    placed: list[str] = []
    exit_name = MANEUVER_EXIT[plan.route]
    ego_dist_to_plaza = s_entry - ego.s0
    t_total = n_steps * DT

    def arm_pose(arm, s, off):
        x, y, yaw = arm.centre.pose(s)
        return x - np.sin(yaw) * off, y + np.cos(yaw) * off, yaw

    # ---- events that shape the ego's lane
    if "stalled" in plan.events:
        adj = 1 - ego_lane if n_lanes >= 2 else None
        if adj is not None and ego_dist_to_plaza > 75:
            s_st = ego.s0 + float(rng.uniform(38, min(50, ego_dist_to_plaza - 30)))
            d_adj = world.lane_offset(adj) - world.lane_offset(ego_lane)
            ego.path = lane_change_path(ego.path, s_st - 36, 18.0, d_adj, s_back=s_st + 9, back_len=18.0)
            ego.tags.append("passes_stalled")
        elif adj is not None:  # pass it on the exit road
            s_st = s_entry + 2 * h + float(rng.uniform(45, 60))
            d_adj = world.lane_offset(adj) - world.lane_offset(ego_lane)
            ego.path = lane_change_path(ego.path, s_st - 36, 18.0, d_adj, s_back=s_st + 9, back_len=18.0)
            ego.tags.append("passes_stalled")
        else:
            s_st = s_entry + 2 * h + float(rng.uniform(35, 60))
            ego.tags.append("stops_for_stalled")
        base = world.route_path("S", ego_lane, exit_name)
        x, y, yaw = base.pose(s_st)
        if sp.free(x, y, yaw, 4.6, 1.9):
            sp.take(x, y, yaw, 4.6, 1.9)
            statics.append(Mover("stalled", "vehicle.car", SIZES["vehicle.car"], xy=(x, y), yaw=yaw))
            placed.append("stalled")

    # ---- parked cars (and the gaps the step-out / pull-out events need)
    gaps: list[tuple[str, float]] = []
    step_s = None
    if "ped_step_out" in plan.events and world.arms["S"].parking is not None:
        p0, p1 = world.arms["S"].parking
        lo, hi = max(p0 + 4, 18.0), min(p1 - 4, ego_dist_to_plaza - 30)
        if hi > lo:
            step_s = float(rng.uniform(lo, hi))
            gaps.append(("S", step_s))
    pull_s = None
    if "cut_in" in plan.events and n_lanes == 1 and world.arms["S"].parking is not None:
        p0, p1 = world.arms["S"].parking
        lo, hi = max(p0 + 4, 12.0), min(p1 - 6, ego_dist_to_plaza - 35)
        if hi > lo:
            pull_s = float(rng.uniform(lo, hi))
            gaps.append(("S", pull_s))
    for arm in world.arms.values():
        if arm.parking is None:
            continue
        for sgn in (1.0, -1.0):
            s = arm.parking[0] + 3.0
            while s < arm.parking[1] - 3.0:
                cat = "vehicle.car"
                L, Wd, _ = SIZES[cat]
                ok = rng.random() < 0.75 and all(not (g_arm == arm.name and sgn == ks and abs(s - g) < L / 2 + 4.0)
                                                 for g_arm, g in gaps)
                if ok:
                    x, y, yaw = arm_pose(arm, s, sgn * (W / 2 + 1.15))
                    heading = yaw if sgn * (1 if st.lht else -1) > 0 else yaw + math.pi
                    if sp.free(x, y, heading, L, Wd, 0.6, 0.1):
                        sp.take(x, y, heading, L, Wd)
                        statics.append(Mover(f"parked{len(statics)}", cat, SIZES[cat], xy=(x, y),
                                             yaw=float(np.angle(np.exp(1j * heading))), parked=True))
                s += L + float(rng.uniform(1.0, 4.0))

    # ---- pedestrians
    ws = st.walk_width
    for arm in world.arms.values():
        for _ in range(int(rng.integers(1, 4))):
            sgn = float(rng.choice([-1, 1]))
            if arm.parking is not None:
                a, b, off = arm.parking[0] + 2, arm.parking[1] - 2, W / 2 + 2.3 + ws / 2
            else:
                a, b, off = 6.0, arm.centre.length - 5, W / 2 + ws / 2
            if b - a < 10:
                continue
            ss = np.linspace(a, b, 40)
            pts = np.stack(arm_pose(arm, ss, sgn * off)[:2], 1)
            if rng.random() < 0.5:
                pts = pts[::-1]
            cat = "human.pedestrian.adult" if rng.random() < 0.85 else "human.pedestrian.child"
            path = WPath(pts)
            peds.append(Mover(f"walker{len(peds)}", cat, SIZES[cat], path=path,
                              s0=float(rng.uniform(0, path.length * 0.5)), v_des=float(rng.uniform(0.9, 1.5)),
                              is_ped=True))
        if rng.random() < 0.35:
            sgn = float(rng.choice([-1, 1]))
            off = W / 2 + ws / 2
            p_a = np.stack(arm_pose(arm, 2.5, sgn * off)[:2])
            p_b = np.stack(arm_pose(arm, 2.5, -sgn * off)[:2])
            p_c = np.stack(arm_pose(arm, 12.0, -sgn * off)[:2])
            path = WPath(np.stack([p_a, p_b, p_c]))
            peds.append(Mover(f"crosser{len(peds)}", "human.pedestrian.adult", SIZES["human.pedestrian.adult"],
                              path=path, v_des=float(rng.uniform(1.1, 1.5)),
                              start_time=float(rng.uniform(0.0, t_total * 0.7)), is_ped=True, seen_horizon=6.0))
    if step_s is not None:
        arm = world.arms["S"]
        p_a = np.stack(arm_pose(arm, step_s, ks * (W / 2 + 2.3 + ws / 2))[:2])
        p_b = np.stack(arm_pose(arm, step_s, -ks * (W / 2 + 2.3 + ws / 2))[:2])
        v_ego = max(ego.v0, 3.0)
        t_arr = (ego_dist_to_plaza - step_s) / v_ego
        peds.append(Mover("step_out", "human.pedestrian.adult", SIZES["human.pedestrian.adult"],
                          path=WPath(np.stack([p_a, p_b])), v_des=1.6,
                          start_time=max(0.5, t_arr - 3.2), is_ped=True, seen_horizon=2.5))
        placed.append("ped_step_out")
    # barriers and cones on the walkway / parking strip edge
    for _ in range(int(rng.integers(0, 4))):
        arm = list(world.arms.values())[int(rng.integers(len(world.arms)))]
        s = float(rng.uniform(20, arm.centre.length - 10))
        sgn = float(rng.choice([-1, 1]))
        extra = 2.3 if arm.parking is not None else 0.0
        x, y, yaw = arm_pose(arm, s, sgn * (W / 2 + extra + ws - 0.5))
        cat = "movable_object.barrier" if rng.random() < 0.6 else "movable_object.trafficcone"
        statics.append(Mover(f"obj{len(statics)}", cat, SIZES[cat], xy=(x, y), yaw=float(yaw)))

    # ---- vehicles
    def add_vehicle(path, s0, v0, v_des, cat, group, tags=(), **kw):
        L, Wd, _ = SIZES[cat]
        if s0 < 0 or s0 > path.length - L:
            return None
        x, y, yaw = path.pose(s0)
        if not sp.free(x, y, yaw, L, Wd):
            return None
        sp.take(x, y, yaw, L, Wd)
        m = Mover(f"veh{len(high) + len(low)}", cat, SIZES[cat], path=path, s0=float(s0), v0=float(v0),
                  v_des=float(v_des), tags=list(tags), **kw)
        (high if group == "high" else low).append((0.0, m))
        return m

    limit = world.arms["S"].speed_limit
    ego_base = world.route_path("S", ego_lane, exit_name)
    leaders = []
    s = ego.s0
    for _ in range(int(rng.choice([0, 1, 1, 2]))):
        s += float(rng.uniform(18, 32))
        m = add_vehicle(ego_base, s, ego.v0 * 0.9, limit * float(rng.uniform(0.8, 1.0)), _category(rng), "high")
        if m is not None:
            leaders.append(m)
    if "hard_brake" in plan.events:
        if not leaders:
            m = add_vehicle(ego_base, ego.s0 + float(rng.uniform(20, 28)), ego.v0, limit * 0.95, "vehicle.car", "high")
            if m is not None:
                leaders.append(m)
        if leaders:
            leaders[0].hard_brake = (float(rng.uniform(3.0, 9.0)), float(rng.uniform(1.5, 3.0)))
            leaders[0].tags.append("hard_brake")
            placed.append("hard_brake")
    for _ in range(int(rng.choice([0, 1, 1]))):
        add_vehicle(ego_base, ego.s0 - float(rng.uniform(12, 30)), ego.v0, limit * float(rng.uniform(0.9, 1.05)),
                    _category(rng), "low")
    if "cut_in" in plan.events:
        if n_lanes >= 2:
            adj = 1 - ego_lane
            s_c = ego.s0 + float(rng.uniform(9, 14))
            s_cut = s_c + float(rng.uniform(6, 12))
            if s_cut + 20 < s_entry - 5:
                d_adj = world.lane_offset(adj) - world.lane_offset(ego_lane)
                path = lane_change_path(ego_base, s_cut, 18.0, 0.0, start_offset=d_adj)
                if add_vehicle(path, s_c, ego.v0 + 1.0, limit, "vehicle.car", "high", ("cut_in",)) is not None:
                    placed.append("cut_in")
        elif pull_s is not None:
            # pull-out from the kerb parking strip into the ego's lane
            d_park = -ks * (W / 2 + 1.15) - world.lane_offset(ego_lane)
            s_c = s_entry - pull_s
            path = lane_change_path(ego_base, s_c + 1.0, 14.0, 0.0, start_offset=d_park)
            if add_vehicle(path, s_c, 0.0, limit * 0.8, "vehicle.car", "high", ("cut_in",)) is not None:
                placed.append("cut_in")
    if n_lanes >= 2:
        adj = 1 - ego_lane
        dst = "N" if "N" in world.arms else exit_name
        path = world.route_path("S", adj, dst)
        for _ in range(int(rng.integers(0, 3))):
            s0 = ego.s0 + float(rng.uniform(-35, 45))
            add_vehicle(path, s0, ego.v0, limit * float(rng.uniform(0.85, 1.05)), _category(rng),
                        "high" if s0 > ego.s0 else "low")
    # cross and oncoming traffic
    for a in world.arms.values():
        if a.name == "S":
            continue
        for _ in range(int(rng.integers(1, 4))):
            dsts = [b for b in world.arms if b != a.name]
            opp = {"N": "S", "E": "W", "W": "E"}[a.name]
            dst = opp if opp in dsts and rng.random() < 0.6 else dsts[int(rng.integers(len(dsts)))]
            k = int(rng.integers(a.n_in))
            path = world.route_path(a.name, k, dst)
            lin = a.lanes_in[k].length
            s0 = float(rng.uniform(0.15, 0.95)) * lin
            v_lim = a.speed_limit
            add_vehicle(path, s0, v_lim * 0.8, v_lim * float(rng.uniform(0.85, 1.0)), _category(rng),
                        "high" if rng.random() < 0.5 else "low")
    # oncoming on the ego's approach road, already past the intersection
    for _ in range(int(rng.integers(1, 3))):
        srcs = [b for b in world.arms if b != "S"]
        src = srcs[int(rng.integers(len(srcs)))]
        k = int(rng.integers(n_lanes))
        path = world.route_path(src, k, "S")
        s_out0 = path.length - world.arms["S"].lanes_out[k].length
        s0 = s_out0 + float(rng.uniform(5, max(ego_dist_to_plaza - 5, 10)))
        add_vehicle(path, s0, limit * 0.85, limit * float(rng.uniform(0.85, 1.0)), _category(rng), "high")
    # cyclists near the kerb
    for _ in range(int(rng.choice([0, 0, 1, 1, 2]))):
        srcs = list(world.arms)
        src = srcs[int(rng.integers(len(srcs)))]
        opp = {"N": "S", "E": "W", "W": "E", "S": "N"}[src]
        if opp not in world.arms:
            continue
        k = world.arms[src].n_in - 1
        kerb = (w / 2 - 0.7) * (1.0 if st.lht else -1.0)
        path = world.route_path(src, k, opp).offset(kerb)
        path = WPath(path.xy)
        s0 = float(rng.uniform(0.1, 0.8)) * path.length
        group = ("high" if s0 > ego.s0 else "low") if src == "S" else ("high" if rng.random() < 0.5 else "low")
        add_vehicle(path, s0, 4.0, float(rng.uniform(3.5, 5.5)), "vehicle.bicycle", group, gap0=1.5, a_max=1.0)

    hi = [m for _, m in high]
    lo = [m for _, m in low]
    hi.sort(key=lambda m: _progress_key(m, world))
    lo.sort(key=lambda m: _progress_key(m, world))
    return peds + statics, hi, lo, placed


def _progress_key(m: Mover, world: World) -> float:
    """Distance the mover still has to the intersection's centre (negative once past): ahead first."""
    xy = m.path.xy
    c = world.origin
    j = int(np.argmin(np.linalg.norm(xy - c, axis=1)))
    return float(m.path.s[j] - m.s0)


# ----------------------------------------------------------------------------- scene


def _quat_yaw(yaw: float) -> list[float]:
    return list(Quaternion(axis=[0, 0, 1], angle=float(yaw)).elements)


@dataclass
class SceneSimulation:
    """One simulated scene, no files (:func:`simulate_scene`); 10 Hz, ``N`` steps.

    ``expert``: the expert's box-centre trajectory; ``ego``: the expert as a :class:`Mover` (its
    ``path`` is the route it drove, lane-change detours included, its ``tags`` what it did);
    ``movers`` / ``agents``: the other road users' movers and trajectories, in the world's
    priority order (the ego left out); ``events``: the long-tail events actually placed.
    """

    world: World
    expert: Traj
    ego: Mover
    movers: list[Mover]
    agents: list[Traj]
    events: list[str]


def keyframe_timestamp(plan: ScenePlan, keyframe: int) -> int:
    """The timestamp (us) the generator gives keyframe ``keyframe`` of ``plan``'s scene."""
    return plan.timestamp0 + keyframe * KEYFRAME_US


def simulate_scene(plan: ScenePlan, attempt: int = 0) -> SceneSimulation:
    """World, movers and trajectories of one scene (no files).  Raises ExpertError if the
    expert's checks fail."""
    rng = np.random.default_rng([plan.seed, attempt])
    style = CITIES[plan.location]
    n_steps = (plan.keyframes - 1) * STEPS_PER_KEYFRAME + 1
    # The road's class sets its speed limit, its lane count and its markings (world.centre_style),
    # and the ego enters at 92-100 % of that limit: the speed follows the road, as the camera
    # sees it (world v2; v1 drew the start speed from a second, independent limit).
    road_class = plan.road_class
    limit = float(style.speed_limits[road_class])
    v0 = limit * float(rng.uniform(0.92, 1.0))
    pre_dist = v0 * float(rng.uniform(3.0, 5.5)) + 10.0
    slot = plan.slot
    origin = (2000.0 + 1000.0 * (slot % 5), 2000.0 + 1000.0 * (slot // 5))
    rot = float(rng.uniform(-math.pi, math.pi))
    force = ("S",) if ("ped_step_out" in plan.events or "cut_in" in plan.events) else ()
    for _ in range(10):
        world = build_world(rng, style, plan.route, origin, rot, pre_dist + 60.0,
                            max(320.0, limit * plan.keyframes * 0.5 + 60.0), plan.curve_in, plan.curve_out, force,
                            road_class=road_class)
        if world_ok(world):
            break
    else:
        raise ExpertError(f"{plan.name}: could not build a non-overlapping road network")
    n_lanes = world.arms["S"].n_out
    toward_kerb = (plan.route == "left") == style.lht
    ego_lane = n_lanes - 1 if (plan.route != "straight" and toward_kerb) else 0
    if plan.route == "straight" and n_lanes > 1:
        ego_lane = int(rng.integers(n_lanes))
    world.ego_lane = ego_lane
    exit_name = MANEUVER_EXIT[plan.route]
    path = world.route_path("S", ego_lane, exit_name)
    s_entry = world.arms["S"].lanes_in[ego_lane].length
    ego = ego_mover(path, s_entry - pre_dist, v0, world.arms["S"].speed_limit)
    first, high, low, placed = spawn(rng, world, plan, ego, s_entry, ego_lane, n_steps)
    movers = first + high + [ego] + low
    trajs = simulate(movers, n_steps)
    i_ego = len(first) + len(high)
    agent_movers = movers[:i_ego] + movers[i_ego + 1:]
    for _ in range(3):
        ego_tr = trajs[i_ego]
        agents = trajs[:i_ego] + trajs[i_ego + 1:]
        problems = verify_expert(ego_tr, agents, world.drivable)
        if not problems:
            break
        # the expert also avoids where the lower-priority movers went; they then react again
        ahead = trajs[:i_ego]
        ego_tr = drive(ego, ahead + trajs[i_ego + 1:], n_steps)
        new_low: list[Traj] = []
        for m in low:
            new_low.append(drive(m, ahead + [ego_tr] + new_low, n_steps))
        trajs = ahead + [ego_tr] + new_low
    if not ego_tr.present.all():
        problems.append("ego reached the end of its path")
    if not kinematics_ok(ego_tr):
        problems.append("ego exceeds acceleration / yaw-rate bounds")
    if problems:
        raise ExpertError(f"{plan.name} (attempt {attempt}): " + "; ".join(problems))
    return SceneSimulation(world, ego_tr, ego, agent_movers, agents, placed)


def visibility_fractions(t: int, lidar, agents: list[Traj], idx: list[int]) -> np.ndarray:
    """Per agent in ``idx``: fraction of 3 rays from the lidar (to its centre and two side points)
    not blocked by a nearer agent taller than 1 m (angular-interval test).  Returns [len(idx)]."""
    if not idx:
        return np.zeros(0)
    lx, ly = lidar
    X = np.array([agents[i].x[t] for i in idx]) - lx
    Y = np.array([agents[i].y[t] for i in idx]) - ly
    size = np.array([agents[i].size for i in idx])
    yaw = np.array([agents[i].yaw[t] for i in idx])
    d = np.hypot(X, Y)
    ang = np.arctan2(Y, X)
    r = 0.4 * size[:, :2].max(1) / np.maximum(d, 1e-3)
    rays = np.stack([ang, ang - r, ang + r], 1)  # [A, 3]
    cor = box_corners(X, Y, yaw, size[:, 0], size[:, 1])  # [A, 4, 2]
    ca = np.arctan2(cor[..., 1], cor[..., 0])
    diff = np.angle(np.exp(1j * (ca[None, None] - rays[:, :, None, None])))  # [A(target), 3, A(blocker), 4]
    spans = (diff.min(-1) < 0) & (diff.max(-1) > 0) & ((diff.max(-1) - diff.min(-1)) < np.pi)
    near = (d[None, :] < d[:, None] - 0.5) & (size[None, :, 2] >= 1.0)  # [target, blocker]
    np.fill_diagonal(near, False)
    blocked = (spans & near[:, None, :]).any(-1)  # [A, 3]
    return 1.0 - blocked.mean(1)


def keyframe_record(root: FsPath, name: str, ts: int, t: int, pose: tuple[float, float, float], agents: list[Traj],
                    movers: list[Mover], sr) -> dict:
    """Render and write one keyframe of scene ``name`` at timestamp ``ts`` (simulation step ``t``), the
    ego's rear axle at ``pose (x, y, yaw)``: the six camera JPEGs, the LIDAR_TOP placeholder and the
    annotations of the agents present within :data:`ANNOTATION_RANGE`. Returns the frame's record
    (ego pose, file names, annotations) for the tables."""
    ox, oy, yaw = (float(v) for v in pose)
    lidar = lidar_xy(ox, oy, yaw)
    anns = []
    present = [i for i, a in enumerate(agents) if a.present[t]]
    boxes = frame_boxes(((i, agents[i].x[t], agents[i].y[t], agents[i].yaw[t], agents[i].size) for i in present),
                        sr.colours, lidar)
    fracs = dict(zip(present, visibility_fractions(t, lidar, agents, present)))
    for i in present:
        m, a = movers[i], agents[i]
        ax, ay = float(a.x[t]), float(a.y[t])
        d = math.hypot(ax - lidar[0], ay - lidar[1])
        if d > ANNOTATION_RANGE:
            continue
        f = float(fracs[i])
        L, Wd, H = a.size
        n_lidar = 0 if (f == 0.0 or d > 50.0) else int(f * 2500 * (L * H + Wd * H) / 2 / max(d, 2.0) ** 2) + 1
        is_veh = m.category.startswith("vehicle")
        n_radar = int(min(6, 120 / max(d, 1.0))) if (is_veh and f > 0 and d <= 50) else 0
        vis = "4" if f == 1.0 and d < 40 else "3" if f >= 0.66 else "2" if f >= 0.33 else "1"
        moving = a.v[t] > 0.3
        if m.category.startswith("human"):
            attr = "pedestrian.moving" if moving else "pedestrian.standing"
        elif m.category == "vehicle.bicycle":
            attr = "cycle.with_rider"
        elif m.category.startswith("vehicle"):
            attr = "vehicle.moving" if moving else "vehicle.parked" if m.parked else "vehicle.stopped"
        else:
            attr = None
        anns.append({"agent": i, "category": m.category, "translation": [ax, ay, H / 2],
                     "size": [Wd, L, H], "rotation": _quat_yaw(float(a.yaw[t])), "visibility": vis,
                     "num_lidar_pts": n_lidar, "num_radar_pts": n_radar, "attribute": attr})
    imgs = sr.renderer.render(sr.raster, (ox, oy), yaw, boxes)
    files = {}
    for ch in CAMERA_CHANNELS:
        fn = f"samples/{ch}/{name}__{ch}__{ts}.jpg"
        p = root / fn
        p.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(p), imgs[ch], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
            raise OSError(f"cv2.imwrite failed for {p}")
        files[ch] = fn
    fn = f"samples/{LIDAR_CHANNEL}/{name}__{LIDAR_CHANNEL}__{ts}.pcd.bin"
    p = root / fn
    p.parent.mkdir(parents=True, exist_ok=True)
    seen = [an for an in anns if an["num_lidar_pts"] > 0]  # one placeholder point per annotation with points
    xy = global_to_lidar([an["translation"][:2] for an in seen], (ox, oy, yaw))
    pts = [[x, y, an["translation"][2] - LIDAR_TRANSLATION[2], 100.0, 0.0] for (x, y), an in zip(xy, seen)]
    np.asarray(pts, np.float32).reshape(-1, 5).tofile(p)
    files[LIDAR_CHANNEL] = fn
    return {"timestamp": ts, "ego_translation": [ox, oy, 0.0], "ego_rotation": _quat_yaw(yaw), "files": files,
            "anns": anns}


def generate_scene(plan: ScenePlan, root: str, max_attempts: int = 5, recovery=None) -> dict:
    """Simulate, verify (re-drawing up to ``max_attempts`` times), render and write one scene's files.

    Returns a picklable record: ego poses, annotations per keyframe, file names, map layers; with
    ``recovery`` (a :class:`~coirl.datamodules.synth.recovery.RecoverySpec`, for a train scene) also
    ``clips``, the scene's recovery clips (:func:`recovery_clips`).
    """
    errors = []
    for attempt in range(max_attempts):
        try:
            sim = simulate_scene(plan, attempt)
            break
        except ExpertError as e:
            errors.append(str(e))
    else:
        raise ExpertError(f"{plan.name}: expert checks failed {max_attempts} times: " + " | ".join(errors))
    world, ego_tr, ego, movers, agents, placed = sim.world, sim.expert, sim.ego, sim.movers, sim.agents, sim.events
    sr = scene_renderer(world, plan.seed, plan.image_size, [m.category for m in movers])
    root = FsPath(root)
    frames = []
    for kf in range(plan.keyframes):
        t = kf * STEPS_PER_KEYFRAME
        yaw = float(ego_tr.yaw[t])
        ox, oy = rear_from_centre(float(ego_tr.x[t]), float(ego_tr.y[t]), yaw)
        frames.append(keyframe_record(root, plan.name, keyframe_timestamp(plan, kf), t, (ox, oy, yaw), agents, movers, sr))
    mb = MapBuilder(plan.location, seed=f"{plan.seed}-{plan.index}")
    add_world_to_map(mb, world)
    desc = f"city={plan.location}; route={plan.route}; events={','.join(placed) if placed else 'none'}"
    rec = {"plan": asdict(plan), "frames": frames, "map_layers": mb.layers, "description": desc,
           "attempts": len(errors) + 1, "errors": errors, "events": placed, "ego_tags": ego.tags}
    if recovery is not None:
        rec["clips"] = recovery_clips(plan, sim, sr, root, recovery)
    return rec


def recovery_clips(plan: ScenePlan, sim: SceneSimulation, sr, root: FsPath, spec) -> list[dict]:
    """The recovery clips of one train scene (:mod:`coirl.datamodules.synth.recovery`), rendered
    and written under ``root`` as scenes ``<scene>-recovery-<j>``: each a record of the form
    :func:`generate_scene` returns, with ``recovery`` (its start and attempts); a clip whose every
    draw failed the expert's checks is ``{"dropped": True, "recovery": ...}`` (no files)."""
    from coirl.datamodules.synth.recovery import RECOVERY_SLOT_US, RECOVERY_T0_US, draw_clip

    spec.check(plan.keyframes)
    out = []
    for j in range(spec.clips_per_scene):
        info, ego = draw_clip(plan, sim, spec, j)
        if ego is None:
            out.append({"dropped": True, "recovery": info})
            continue
        k0 = info["first_keyframe"]
        clip = replace(plan, name=f"{plan.name}-recovery-{j}", keyframes=spec.keyframes, events=[],
                       timestamp0=plan.timestamp0 + RECOVERY_T0_US + j * RECOVERY_SLOT_US, extra={"recovery_of": plan.name})
        frames = [keyframe_record(root, clip.name, keyframe_timestamp(clip, kf), (k0 + kf) * STEPS_PER_KEYFRAME,
                                  tuple(ego[kf * STEPS_PER_KEYFRAME, :3]), sim.agents, sim.movers, sr)
                  for kf in range(spec.keyframes)]
        desc = (f"city={plan.location}; route={plan.route}; recovery of {plan.name} from keyframe {k0}: "
                f"{info['lateral_m']:+.2f} m, {math.degrees(info['yaw_rad']):+.1f} deg")
        out.append({"plan": asdict(clip), "frames": frames, "map_layers": {}, "description": desc, "attempts": 1,
                    "errors": [], "events": [], "ego_tags": ["recovery"], "recovery": info})
    return out


def _worker(args):
    plan, root, recovery = args
    return generate_scene(plan, root, recovery=recovery)


def scene_splits(plans: list[ScenePlan], val_fraction: float) -> list[str]:
    """``train`` or ``val`` per plan: every ``1 / val_fraction``-th scene of a location goes to val,
    the count rotated by the location's index so that small worlds still get val scenes."""
    period = max(int(round(1.0 / val_fraction)), 2) if val_fraction > 0 else 0
    per_loc: dict[str, int] = {}
    out = []
    for plan in plans:
        k = per_loc.get(plan.location, 0)
        per_loc[plan.location] = k + 1
        shift = LOCATIONS.index(plan.location)
        out.append("val" if period and (k + shift) % period == period - 1 else "train")
    return out


# ----------------------------------------------------------------------------- commands


def keyframe_commands(frames: list[dict]) -> list[int]:
    """VAD's command per keyframe (the VAD / ST-P3 evaluation protocol) from the written ego poses, as a reader
    (``prepare``) derives it: 0 right, 1 left, 2 straight."""
    from coirl.datamodules.schema import N_FUTURE, command_from_future

    lid = []
    for fr in frames:
        q = Quaternion(fr["ego_rotation"])
        pos = np.asarray(fr["ego_translation"]) + q.rotate(np.asarray(LIDAR_TRANSLATION))
        lid.append((pos, q * LIDAR_ROTATION))
    cmds = []
    for i in range(len(frames)):
        j = min(i + N_FUTURE, len(frames) - 1)
        pos, q = lid[i]
        local = q.inverse.rotate(lid[j][0] - pos)
        cmds.append(command_from_future(float(local[0])))
    return cmds


# ----------------------------------------------------------------------------- top level


def _complete(version_dir: FsPath) -> bool:
    return version_dir.is_dir() and all((version_dir / f"{t}.json").exists() for t in TABLES)


def synthesize(out: str | FsPath, preset: str = "demo", seed: int = 0, scenes: int | None = None,
               image_size: tuple[int, int] | None = None, version: str = "v1.0-synth",
               workers: int | None = None, keyframes: int | None = None, overwrite: bool = False,
               event_rates: dict | None = None, val_fraction: float | None = None,
               progress: bool = True) -> FsPath:
    """Generate a synthetic nuScenes-format dataset into ``out`` (the dataroot); returns ``out``.

    Writes ``out/<version>/`` (13 tables + splits.json), ``out/maps/expansion/<location>.json``,
    the map placeholder PNGs, ``out/samples/<channel>/*`` and ``out/synth_meta.json``
    (plans, events, per-command keyframe shares, timing).  The whole dataroot is built in a
    temporary directory beside ``out`` and renamed onto it at the end.

    Args:
        image_size: (width, height) of the camera JPEGs.
        keyframes: keyframes per scene (2 Hz); preset default 40 = 20 s.
        overwrite: replace an existing complete ``out/<version>``.
        progress: print a line to stderr about every 10 % of the scenes.
    """
    t_start = time.time()
    out = FsPath(out)
    if _complete(out / version) and not overwrite:
        raise FileExistsError(f"{out / version} already holds a complete dataset; pass overwrite=True to replace it")
    plans = plan_scenes(preset, seed, scenes, keyframes, image_size, event_rates)
    vf = PRESETS[preset]["val_fraction"] if val_fraction is None else float(val_fraction)
    from coirl.datamodules.synth.recovery import RecoverySpec

    recovery = RecoverySpec.of(PRESETS[preset].get("recovery"))
    if recovery is not None:
        recovery.check(plans[0].keyframes)
    splits = scene_splits(plans, vf)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = FsPath(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        nw = (os.cpu_count() or 1) if workers is None else int(workers)
        jobs = [(p, str(tmp), recovery if sp == "train" else None) for p, sp in zip(plans, splits)]
        if nw > 1 and len(plans) > 1:
            with mp.get_context("fork").Pool(min(nw, len(plans))) as pool:
                results = _with_progress(pool.imap(_worker, jobs), len(jobs), out, progress, t_start)
        else:
            results = _with_progress(map(_worker, jobs), len(jobs), out, progress, t_start)
        meta = _write_tables(tmp, version, seed, plans, results, splits)
        meta["seconds"] = round(time.time() - t_start, 2)
        meta["preset"] = preset
        meta["world_version"] = WORLD_VERSION
        with open(tmp / "synth_meta.json", "w") as fh:
            json.dump(meta, fh, indent=1)
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _with_progress(results, total: int, out: FsPath, progress: bool, t_start: float) -> list:
    """Collect ``results`` (an iterator of scene records), printing ``synth: k/total scenes`` lines."""
    done: list = []
    step = max(1, total // 10)
    for r in results:
        done.append(r)
        if progress and (len(done) % step == 0 or len(done) == total):
            print(f"synth: {out}: {len(done)}/{total} scenes ({time.time() - t_start:.0f} s)", file=sys.stderr, flush=True)
    return done


def world_version_of(dataroot: str | FsPath) -> int | None:
    """The ``world_version`` in ``<dataroot>/synth_meta.json`` (1 for worlds written before it
    was recorded), or None when the dataroot holds no synthetic world."""
    meta = FsPath(dataroot) / "synth_meta.json"
    if not meta.is_file():
        return None
    with open(meta) as fh:
        return int(json.load(fh).get("world_version", 1))


def _add_scene(w: NuScenesWriter, plan: ScenePlan, res: dict, rig: dict, cs: dict) -> None:
    """The log, scene, samples, ego poses, sample data, instances and annotations of one scene record."""
    log = w.add_log(plan.location, logfile=f"synth-{plan.location}-{plan.index:04d}", date_captured="2026-01-01")
    sc = w.add_scene(plan.name, log, res["description"])
    inst: dict[int, str] = {}
    for fr in res["frames"]:
        smp = w.add_sample(sc, fr["timestamp"])
        ep = w.add_ego_pose(fr["ego_translation"], fr["ego_rotation"], fr["timestamp"])
        for ch in (*CAMERA_CHANNELS, LIDAR_CHANNEL):
            cam = rig.get(ch)
            w.add_sample_data(smp, ep, cs[ch], fr["files"][ch], "jpg" if cam else "pcd",
                              cam.width if cam else 0, cam.height if cam else 0, fr["timestamp"])
        for an in fr["anns"]:
            if an["agent"] not in inst:
                inst[an["agent"]] = w.add_instance(an["category"])
            attrs = [w.attribute_token(an["attribute"])] if an["attribute"] else []
            w.add_annotation(smp, inst[an["agent"]], an["translation"], an["size"], an["rotation"],
                             an["visibility"], an["num_lidar_pts"], an["num_radar_pts"], attrs)


def _write_tables(root: FsPath, version: str, seed: int, plans: list[ScenePlan], results: list[dict],
                  scene_split: list[str]) -> dict:
    """The tables, splits and map expansions of the scenes, then of their recovery clips (train
    split only, after every scene, so the scenes' tokens do not depend on the clips); returns the
    world's meta (``scenes``: the scenes alone; ``recovery``: the clips, when there are any)."""
    w = NuScenesWriter(root, version, seed=seed)
    w.add_default_sensors()
    rig = camera_rig(tuple(plans[0].image_size))
    cs = {ch: w.add_calibrated_sensor(ch, cam.t, cam.rotation_wxyz, cam.K) for ch, cam in rig.items()}
    cs[LIDAR_CHANNEL] = w.add_calibrated_sensor(LIDAR_CHANNEL, LIDAR_TRANSLATION, list(LIDAR_ROTATION.elements))
    layers_by_loc: dict[str, dict] = {}
    splits: dict[str, list[str]] = {"train": [], "val": []}
    counts = np.zeros(3, int)
    scene_meta = []
    for plan, res, split in zip(plans, results, scene_split):
        _add_scene(w, plan, res, rig, cs)
        cmds = keyframe_commands(res["frames"])
        c = np.bincount(cmds, minlength=3)
        counts += c
        splits[split].append(plan.name)
        city = city_of(plan.location)
        splits.setdefault(f"{split}_{city}", []).append(plan.name)
        splits.setdefault(f"{split}_{plan.location}", []).append(plan.name)
        splits.setdefault(f"all_{city}", []).append(plan.name)
        lay = layers_by_loc.setdefault(plan.location, {})
        for key, val in res["map_layers"].items():
            if isinstance(val, dict):
                lay.setdefault(key, {}).update(val)
            else:
                lay.setdefault(key, []).extend(val)
        scene_meta.append({"name": plan.name, "location": plan.location, "route": plan.route,
                           "events": res["events"], "ego": res["ego_tags"], "attempts": res["attempts"],
                           "commands": {"right": int(c[0]), "left": int(c[1]), "straight": int(c[2])}})
    clips, dropped = [], []
    for res in results:  # the recovery clips: train only, after every scene
        for clip in res.get("clips", []):
            if clip.get("dropped"):
                dropped.append(clip["recovery"])
                continue
            cplan = ScenePlan(**{**clip["plan"], "image_size": tuple(clip["plan"]["image_size"])})
            _add_scene(w, cplan, clip, rig, cs)
            city = city_of(cplan.location)
            for key in ("train", f"train_{city}", f"train_{cplan.location}"):
                splits.setdefault(key, []).append(cplan.name)
            c = np.bincount(keyframe_commands(clip["frames"]), minlength=3)
            clips.append({"name": cplan.name, "location": cplan.location, **clip["recovery"],
                          "commands": {"right": int(c[0]), "left": int(c[1]), "straight": int(c[2])}})
    for key in [k for k in splits if k.startswith("val")]:
        splits["test" + key[3:]] = list(splits[key])
    for city in ("singapore", "boston"):
        for sp_ in ("train", "val", "test", "all"):
            splits.setdefault(f"{sp_}_{city}", [])
    for loc, lay in layers_by_loc.items():
        write_map_expansion(root, loc, lay)
    w.write(splits=splits, map_locations=layers_by_loc.keys())
    tot = counts.sum()
    meta = {"seed": seed, "version": version, "scenes": scene_meta,
            "command_share": {"right": float(counts[0] / tot), "left": float(counts[1] / tot),
                              "straight": float(counts[2] / tot)},
            "redraws": int(sum(r["attempts"] - 1 for r in results))}
    if clips or dropped:
        meta["recovery"] = {"clips": clips, "dropped": dropped}
    return meta


__all__ = ["WORLD_VERSION", "world_version_of", "PRESETS", "ScenePlan", "SceneSimulation", "plan_scenes", "simulate_scene",
           "keyframe_timestamp", "generate_scene", "keyframe_commands", "synthesize"]
