"""The synthetic world: nuScenes on-disk format, splits, commands, expert safety, cameras, determinism."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion
from shapely.geometry import Polygon
from shapely.ops import unary_union

from coirl.datamodules.schema import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT, command_from_future
from coirl.datamodules.synth import NuScenesWriter, MapBuilder, PRESETS, synthesize, write_map_expansion
from coirl.datamodules.synth.cameras import CLASS_COLOURS, render_frame
from coirl.datamodules.synth.generate import plan_scenes
from coirl.datamodules.synth.world import CITIES, build_world
from coirl.datamodules.synth.writer import LOCATIONS, TABLES

VERSION = "v1.0-synth"
SIZE = (192, 112)


@pytest.fixture(scope="module")
def world_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "world"
    synthesize(root, preset="demo", seed=3, scenes=4, keyframes=24, image_size=SIZE, workers=2)
    return root


@pytest.fixture(scope="module")
def nusc(world_root) -> NuScenes:
    return NuScenes(VERSION, str(world_root), verbose=False)


# ----------------------------------------------------------------------------- format

REFS = {  # field -> table it points to
    "category_token": "category", "instance_token": "instance", "sample_token": "sample",
    "scene_token": "scene", "log_token": "log", "sensor_token": "sensor", "ego_pose_token": "ego_pose",
    "calibrated_sensor_token": "calibrated_sensor", "visibility_token": "visibility",
    "first_sample_token": "sample", "last_sample_token": "sample",
    "first_annotation_token": "sample_annotation", "last_annotation_token": "sample_annotation",
}


def check_references(root: Path, version: str) -> int:
    """Every *_token, token list and prev/next resolves; returns the number of references checked."""
    tables = {t: json.load(open(root / version / f"{t}.json")) for t in TABLES}
    tokens = {t: {r["token"] for r in recs} for t, recs in tables.items()}
    for t, recs in tables.items():
        assert len(tokens[t]) == len(recs), f"{t}: duplicate tokens"
        assert all(len(r["token"]) == 32 or t == "visibility" for r in recs), t
    n = 0
    for t, recs in tables.items():
        for r in recs:
            for key, val in r.items():
                if key in REFS:
                    assert val in tokens[REFS[key]], f"{t}.{key} -> {val} unresolved"
                    n += 1
                elif key in ("prev", "next"):
                    assert val == "" or val in tokens[t], f"{t}.{key} -> {val} unresolved"
                    n += 1
                elif key == "attribute_tokens":
                    assert all(a in tokens["attribute"] for a in val)
                    n += len(val)
                elif key == "log_tokens":
                    assert all(a in tokens["log"] for a in val)
                    n += len(val)
    covered = {lt for m in tables["map"] for lt in m["log_tokens"]}
    assert covered == tokens["log"]
    for m in tables["map"]:
        assert (root / m["filename"]).exists()
    return n


def test_writer_tiny_world_loads(tmp_path):
    w = NuScenesWriter(tmp_path, "v1.0-tiny", seed=1)
    sens = w.add_default_sensors()
    log = w.add_log("boston-seaport")
    sc = w.add_scene("scene-0001", log, "tiny")
    cs = {ch: w.add_calibrated_sensor(ch, [1, 0, 1.5], [1, 0, 0, 0], None if ch == "LIDAR_TOP" else np.eye(3))
          for ch in sens}
    inst = w.add_instance("vehicle.truck")
    for k in range(3):
        ts = 1_000_000 + 500_000 * k
        smp = w.add_sample(sc, ts)
        ep = w.add_ego_pose([k, 0, 0], [1, 0, 0, 0], ts)
        for ch in sens:
            w.add_sample_data(smp, ep, cs[ch], f"samples/{ch}/{k}.jpg", "jpg", 8, 8, ts)
        w.add_annotation(smp, inst, [10 + k, 0, 1], [2.5, 8, 3], [1, 0, 0, 0], visibility="3",
                         attribute_tokens=[w.attribute_token("vehicle.moving")])
    w.write(splits={"train": ["scene-0001"]})
    mb = MapBuilder("boston-seaport")
    da = mb.add_polygon([[0, -5], [100, -5], [100, 5], [0, 5]])
    mb.add_record("drivable_area", polygon_tokens=[da])
    write_map_expansion(tmp_path, "boston-seaport", mb.layers)
    n = NuScenes("v1.0-tiny", str(tmp_path), verbose=False)
    assert n.scene[0]["nbr_samples"] == 3
    assert n.instance[0]["nbr_annotations"] == 3
    s1 = n.get("sample", n.scene[0]["first_sample_token"])
    assert set(s1["data"]) == set(sens)
    assert n.get("sample_annotation", s1["anns"][0])["category_name"] == "vehicle.truck"
    nmap = NuScenesMap(str(tmp_path), "boston-seaport")
    assert nmap.layers_on_point(50, 0)["drivable_area"] == nmap.drivable_area[0]["token"]
    assert nmap.layers_on_point(50, 20)["drivable_area"] == ""
    assert check_references(tmp_path, "v1.0-tiny") > 20
    with pytest.raises(ValueError, match="category.name"):
        w.add_instance("vehicle.spaceship")
    with pytest.raises(ValueError, match="splits.json"):
        w.write(splits={"train": ["scene-9999"]})


def test_devkit_loads_world(world_root, nusc):
    assert len(nusc.scene) == 4
    assert {nusc.get("log", s["log_token"])["location"] for s in nusc.scene} == set(LOCATIONS)
    for s in nusc.scene:
        assert s["nbr_samples"] == 24
        assert s["name"].startswith("scene-") and "route=" in s["description"] and "events=" in s["description"]
        smp = nusc.get("sample", s["first_sample_token"])
        ts = []
        while True:
            ts.append(smp["timestamp"])
            assert len(smp["data"]) == 7
            if not smp["next"]:
                break
            smp = nusc.get("sample", smp["next"])
        assert np.all(np.diff(ts) == 500_000)
    cams = [sd for sd in nusc.sample_data if sd["channel"] == "CAM_FRONT"]
    assert all((world_root / sd["filename"]).exists() and sd["width"] == SIZE[0] for sd in cams)
    cs = nusc.get("calibrated_sensor", cams[0]["calibrated_sensor_token"])
    assert cs["camera_intrinsic"][0][0] == pytest.approx(1266.4 * SIZE[0] / 1600, rel=1e-6)
    names = {c["name"] for c in nusc.category}
    assert {"vehicle.car", "human.pedestrian.adult"} <= names
    vis = {a["visibility_token"] for a in nusc.sample_annotation}
    assert vis <= {"1", "2", "3", "4"} and len(vis) >= 2
    pts = np.array([a["num_lidar_pts"] for a in nusc.sample_annotation])
    assert (pts == 0).any() and (pts > 0).mean() > 0.3
    assert check_references(world_root, VERSION) > 1000
    for loc in LOCATIONS:
        m = NuScenesMap(str(world_root), map_name=loc)
        assert m.drivable_area and m.lane and m.ped_crossing and m.walkway and m.road_divider and m.stop_line
        lane = m.lane[0]
        assert lane["left_lane_divider_segments"] and lane["token"] in m.connectivity
        assert m.get_arcline_path(lane["token"])
        # dense line sampling: consecutive divider nodes at most ~1.5 m apart
        nodes = [m.get("node", t) for t in m.road_divider[0]["node_tokens"]]
        xy = np.array([[n["x"], n["y"]] for n in nodes])
        assert np.linalg.norm(np.diff(xy, axis=0), axis=1).max() <= 1.6


def test_splits_disjoint(world_root, nusc):
    splits = json.load(open(world_root / VERSION / "splits.json"))
    names = {s["name"] for s in nusc.scene}
    assert set(splits["train"]) | set(splits["val"]) == names
    assert not set(splits["train"]) & set(splits["val"])
    assert splits["test"] == splits["val"] and splits["val"]
    loc = {s["name"]: nusc.get("log", s["log_token"])["location"] for s in nusc.scene}
    for city in ("singapore", "boston"):
        tr, va = set(splits[f"train_{city}"]), set(splits[f"val_{city}"])
        assert not tr & va
        assert all(loc[n].startswith(city) for n in tr | va | set(splits[f"all_{city}"]))
    assert splits["train_singapore"] and splits["val_boston"]
    assert not set(splits["all_singapore"]) & set(splits["all_boston"])


def _lidar_poses(nusc, scene):
    """Per keyframe: (lidar global xy, lidar rotation) from the devkit tables."""
    out = []
    tok = scene["first_sample_token"]
    while tok:
        smp = nusc.get("sample", tok)
        sd = nusc.get("sample_data", smp["data"]["LIDAR_TOP"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        q_e, q_l = Quaternion(ep["rotation"]), Quaternion(cs["rotation"])
        pos = np.array(ep["translation"]) + q_e.rotate(np.array(cs["translation"]))
        out.append((smp, pos, q_e * q_l))
        tok = smp["next"]
    return out


def test_commands_demo_plan_and_world(nusc):
    plans = plan_scenes("demo", seed=0)
    routes = [p.route for p in plans]
    assert len(plans) == PRESETS["demo"]["scenes"] == 56
    assert routes.count("left") >= 20 and routes.count("right") >= 20 and routes.count("straight") >= 10
    for p in plans:  # the exit curve reinforces the junction maneuver
        if p.route in ("left", "right"):
            assert np.sign(p.curve_out) == (1 if p.route == "left" else -1) and abs(p.curve_out) >= 0.9
        else:
            assert abs(p.curve_in) >= 0.7
    assert {len({p.location for p in plans[i::4]}) for i in range(4)} == {1}
    # commands over the fixture world's keyframes, by the VAD rule in the LIDAR_TOP frame
    counts = np.zeros(3, int)
    for sc in nusc.scene:
        poses = _lidar_poses(nusc, sc)
        for i, (_, pos, q) in enumerate(poses):
            j = min(i + 6, len(poses) - 1)
            local = q.inverse.rotate(poses[j][1] - pos)
            counts[command_from_future(float(local[0]))] += 1
    assert counts.sum() == 4 * 24
    assert counts[CMD_LEFT] > 0 and counts[CMD_RIGHT] > 0 and counts[CMD_STRAIGHT] > 0


def test_expert_never_overlaps_and_stays_on_road(world_root, nusc):
    maps = {loc: NuScenesMap(str(world_root), map_name=loc) for loc in LOCATIONS}
    checked = 0
    for sc in nusc.scene:
        loc = nusc.get("log", sc["log_token"])["location"]
        m = maps[loc]
        drivable = unary_union([m.extract_polygon(p) for rec in m.drivable_area for p in rec["polygon_tokens"]])
        for smp, pos, q in _lidar_poses(nusc, sc):
            fwd = q.rotate(np.array([0.0, 1.0, 0.0]))[:2]  # lidar y = forward
            fwd /= np.linalg.norm(fwd)
            left = np.array([-fwd[1], fwd[0]])
            c = pos[:2] + 0.5 * fwd
            ego = Polygon([c + sx * 2.042 * fwd + sy * 0.925 * left for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))])
            assert drivable.buffer(0.1).contains(ego), f"{sc['name']}: ego off the drivable area"
            for at in smp["anns"]:
                box = nusc.get_box(at)
                poly = Polygon(box.bottom_corners()[:2].T)
                assert ego.intersection(poly).area < 1e-6, f"{sc['name']}: ego overlaps {box.name}"
                checked += 1
    assert checked > 500


def _project(cs, pos_ego, yaw, corners_global):
    """Project global points [N, 3] with a written calibrated_sensor + ego pose -> pixels [N, 2], depth [N]."""
    q_e = Quaternion(axis=[0, 0, 1], angle=yaw)
    p = np.array([q_e.inverse.rotate(c - pos_ego) for c in corners_global])
    q_c = Quaternion(cs["rotation"])
    pc = np.array([q_c.inverse.rotate(x - np.array(cs["translation"])) for x in p])
    K = np.array(cs["camera_intrinsic"])
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:3], pc[:, 2]


def test_vehicle_ahead_appears_in_cam_front(nusc):
    rng = np.random.default_rng(0)
    world = build_world(rng, CITIES["boston-seaport"], "straight", (2000.0, 2000.0), 0.4, 120.0, 150.0)
    lane = world.arms["S"].lanes_in[0]
    s_ego = lane.length - 60.0
    x, y, yaw = (float(v) for v in lane.pose(s_ego))
    xa, ya, yawa = (float(v) for v in lane.pose(s_ego + 15.0 + 1.44))
    car = {"x": xa, "y": ya, "yaw": yawa, "length": 4.6, "width": 1.9, "height": 1.65,
           "colour": CLASS_COLOURS["vehicle.car"]}
    without = render_frame(world, SIZE, (x, y), yaw, [])["CAM_FRONT"].astype(float)
    with_car = render_frame(world, SIZE, (x, y), yaw, [car])["CAM_FRONT"].astype(float)
    cs = next(c for c in nusc.calibrated_sensor
              if nusc.get("sensor", c["sensor_token"])["channel"] == "CAM_FRONT")
    c, s = math.cos(yawa), math.sin(yawa)
    corners = np.array([[xa + c * u * 2.3 - s * v * 0.95, ya + s * u * 2.3 + c * v * 0.95, z]
                        for u in (1, -1) for v in (1, -1) for z in (0.0, 1.65)])
    uv, depth = _project(cs, np.array([x, y, 0.0]), yaw, corners)
    assert (depth > 10).all()
    u0, v0 = np.floor(uv.min(0)).astype(int)
    u1, v1 = np.ceil(uv.max(0)).astype(int)
    assert 0 < u0 < u1 < SIZE[0] and 0 < v0 < v1 < SIZE[1]
    diff = np.abs(with_car - without).mean(-1)
    inside = np.zeros(diff.shape, bool)
    inside[v0 + 1:v1 - 1, u0 + 1:u1 - 1] = True
    grown = np.zeros(diff.shape, bool)
    grown[max(v0 - 2, 0):v1 + 2, max(u0 - 2, 0):u1 + 2] = True
    assert diff[inside].mean() > 30.0
    assert diff[~grown].mean() < 0.5


def test_deterministic_and_refuses_overwrite(tmp_path):
    kw = dict(preset="demo", seed=5, scenes=2, keyframes=6, image_size=(96, 64), workers=1)
    a = synthesize(tmp_path / "a", **kw)
    b = synthesize(tmp_path / "b", **kw)
    for f in ("sample_annotation.json", "ego_pose.json", "scene.json"):
        assert (a / VERSION / f).read_bytes() == (b / VERSION / f).read_bytes()
    sd = json.load(open(a / VERSION / "sample_data.json"))
    img = next(r["filename"] for r in sd if r["filename"].endswith(".jpg"))
    assert (a / img).read_bytes() == (b / img).read_bytes()
    assert (a / "maps/expansion/singapore-onenorth.json").read_bytes() == \
        (b / "maps/expansion/singapore-onenorth.json").read_bytes()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        synthesize(tmp_path / "a", **kw)
    c = synthesize(tmp_path / "a", **dict(kw, seed=6), overwrite=True)
    assert (c / VERSION / "sample_annotation.json").read_bytes() != (b / VERSION / "sample_annotation.json").read_bytes()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("seed", [0, 1, 5])
def test_demo_mix_is_planned_not_drawn(seed):
    """Routes, road classes, curve signs and curve presence are the same for every seed; only
    magnitudes move with the seed (world v2)."""
    ref, plans = plan_scenes("demo", seed=0), plan_scenes("demo", seed=seed)
    key = lambda p: (p.location, p.route, p.road_class, np.sign(p.curve_in), np.sign(p.curve_out))  # noqa: E731
    assert [key(p) for p in plans] == [key(p) for p in ref]
    for loc in LOCATIONS:  # every road class of a city appears
        classes = {p.road_class for p in plans if p.location == loc}
        assert classes == set(range(len(CITIES[loc].speed_limits))), loc


@pytest.mark.parametrize("location", LOCATIONS)
def test_road_class_sets_lanes_markings_and_limit(location):
    """The slowest class is one lane a way with a dashed centre line; the approach arm's limit
    is exactly the class's limit; the ego starts at 92-100 % of it (world v2)."""
    from coirl.datamodules.synth.generate import simulate_scene
    from coirl.datamodules.synth.world import centre_style

    st = CITIES[location]
    for k, limit in enumerate(st.speed_limits):
        world = build_world(np.random.default_rng(k), st, "left", (2000.0, 2000.0), 0.3, 120.0, 150.0, road_class=k)
        assert world.arms["S"].n_out == st.lanes_per_dir[k]
        assert world.arms["S"].speed_limit == limit
        assert world.centre == centre_style(st, k)
        assert all(limit * 0.9 <= a.speed_limit <= limit for a in world.arms.values())
    assert centre_style(st, 0) == "dashed"
    plan = next(p for p in plan_scenes("demo", seed=3) if p.location == location)
    ego_tr = simulate_scene(plan).expert
    limit = st.speed_limits[plan.road_class]
    assert 0.92 * limit - 1e-6 <= ego_tr.v[0] <= limit + 1e-6


def test_ground_texture_survives_the_demo_resolution():
    """World v3's ground texture: deterministic per seed, and its coarse part (what the cameras
    still resolve at demo resolution, and what model.motion matches) survives 1.2 m averaging,
    which the 0.2 m grain of world v2 (std 5) did not (std ~0.8 after averaging)."""
    import numpy as np

    from coirl.datamodules.synth.cameras import TEXTURE_COARSE_STD, ground_texture

    a = ground_texture(np.random.default_rng(3), 240, 360, 0.2)
    assert a.shape == (240, 360, 1) and a.dtype == np.int16
    assert np.array_equal(a, ground_texture(np.random.default_rng(3), 240, 360, 0.2))
    blocks = a[..., 0].reshape(40, 6, 60, 6).mean((1, 3))
    assert blocks.std() > 0.5 * TEXTURE_COARSE_STD
    assert abs(float(a.mean())) < 2.0


# ----------------------------------------------------------------------------- shared with coirl.sim


def test_frames_are_the_written_calibration_chain():
    """The world's frame maths (datamodules/synth/frames.py) is the chain a reader builds from the
    tables: ego pose (rear axle) @ LIDAR_TOP's calibrated_sensor, within 1e-9 m; its offsets and round trips."""
    from coirl.datamodules.prepare import make_transform
    from coirl.datamodules.synth.frames import (EGO_BOX_OFFSET, centre_from_rear, global_to_lidar, lidar_to_global,
                                                lidar_xy, plan_to_global, rear_from_centre)
    from coirl.datamodules.synth.rig import LIDAR_ROTATION, LIDAR_TRANSLATION

    assert EGO_BOX_OFFSET == pytest.approx(0.943713 + 0.5, abs=1e-12)
    # ego at the origin heading +x: the lidar 0.943713 m ahead; 10 m ahead of it is (0, 10), 5 m to its left (-5, 0)
    np.testing.assert_allclose(lidar_xy(0.0, 0.0, 0.0), [0.943713, 0.0], atol=1e-12)
    np.testing.assert_allclose(global_to_lidar([[10.943713, 0.0], [0.943713, 5.0]], (0.0, 0.0, 0.0)),
                               [[0.0, 10.0], [-5.0, 0.0]], atol=1e-12)
    lidar2ego = make_transform(LIDAR_TRANSLATION, LIDAR_ROTATION.elements)
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = (rng.uniform(-3000, 3000), rng.uniform(-3000, 3000), rng.uniform(-math.pi, math.pi))
        l2g = make_transform([pose[0], pose[1], 0.0], Quaternion(axis=[0, 0, 1], angle=pose[2]).elements) @ lidar2ego
        pts = rng.uniform(-60, 60, (5, 2)) + np.asarray(pose[:2])
        g2l = np.linalg.inv(l2g)
        want = (np.c_[pts, np.zeros(5)] @ g2l[:3, :3].T + g2l[:3, 3])[:, :2]
        np.testing.assert_allclose(global_to_lidar(pts, pose), want, rtol=0, atol=1e-9)
        np.testing.assert_allclose(lidar_to_global(global_to_lidar(pts, pose), pose), pts, rtol=0, atol=1e-9)
        np.testing.assert_allclose(lidar_xy(*pose), l2g[:2, 3], rtol=0, atol=1e-9)
        cx, cy = centre_from_rear(*pose)
        assert math.hypot(cx - pose[0], cy - pose[1]) == pytest.approx(EGO_BOX_OFFSET, abs=1e-9)
        np.testing.assert_allclose(rear_from_centre(cx, cy, pose[2]), pose[:2], rtol=0, atol=1e-9)
    # a plan of 1 m steps straight ahead, the ego heading global +y: the lidar now, then 1 m apart along +y
    g = plan_to_global(np.array([[0.0, 1.0]] * 6), (0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(g, np.stack([np.zeros(7), 0.943713 + np.arange(7.0)], 1), atol=1e-12)


def test_written_ego_poses_timestamps_and_lidar_points_are_the_frames(world_root, nusc):
    """Scene 1 as written: keyframe timestamps are keyframe_timestamp, ego_pose is rear_from_centre of
    the re-simulated expert, exactly, and the LIDAR_TOP file holds one point per annotation with
    points, at global_to_lidar of its centre."""
    from coirl.datamodules.synth.frames import global_to_lidar, rear_from_centre
    from coirl.datamodules.synth.generate import STEPS_PER_KEYFRAME, keyframe_timestamp, simulate_scene

    meta = json.load(open(world_root / "synth_meta.json"))
    plan = plan_scenes("demo", seed=3, scenes=4, keyframes=24, image_size=SIZE)[0]
    sim = simulate_scene(plan, meta["scenes"][0]["attempts"] - 1)
    assert len(sim.movers) == len(sim.agents) and sim.expert.n == (plan.keyframes - 1) * STEPS_PER_KEYFRAME + 1
    assert sim.events == meta["scenes"][0]["events"] and sim.ego.tags == meta["scenes"][0]["ego"]
    scene = next(s for s in nusc.scene if s["name"] == plan.name)
    tok, kf, n_points = scene["first_sample_token"], 0, 0
    while tok:
        smp = nusc.get("sample", tok)
        assert smp["timestamp"] == keyframe_timestamp(plan, kf)
        sd = nusc.get("sample_data", smp["data"]["LIDAR_TOP"])
        t = kf * STEPS_PER_KEYFRAME
        yaw = float(sim.expert.yaw[t])
        ox, oy = rear_from_centre(float(sim.expert.x[t]), float(sim.expert.y[t]), yaw)
        assert nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2] == [ox, oy]
        anns = [nusc.get("sample_annotation", a) for a in smp["anns"]]
        centres = np.array([a["translation"][:2] for a in anns if a["num_lidar_pts"] > 0]).reshape(-1, 2)
        pts = np.fromfile(world_root / sd["filename"], np.float32).reshape(-1, 5)
        want = global_to_lidar(centres, (ox, oy, yaw)).astype(np.float32)
        np.testing.assert_array_equal(np.sort(pts[:, :2], axis=0), np.sort(want, axis=0))
        n_points += len(pts)
        tok, kf = smp["next"], kf + 1
    assert kf == plan.keyframes and n_points > 0


def test_rig_calibration_projects_cam_fronts_axis_to_its_principal_point():
    """rig_calibration's lidar2img (the exporter's and the closed loop's): a point 20 m along CAM_FRONT's
    optical axis lands on the principal point of the scaled intrinsics, at depth 20 m."""
    from coirl.datamodules.schema import CAMERAS
    from coirl.datamodules.synth.rig import CAMERA_MOUNTS, LIDAR_TRANSLATION, rig_calibration

    calib = rig_calibration((400, 224))
    l2i = calib.lidar2img()
    assert l2i.shape == (6, 4, 4) and calib.size.tolist() == [[400, 224]] * 6
    (tx, ty, tz), _, (_, cx, cy) = CAMERA_MOUNTS["CAM_FRONT"]
    ego = np.array([tx + 20.0, ty, tz])  # ego frame (x forward, y left); the lidar's x is the ego's right
    p = np.array([-(ego[1] - LIDAR_TRANSLATION[1]), ego[0] - LIDAR_TRANSLATION[0], ego[2] - LIDAR_TRANSLATION[2], 1.0])
    u, v, z, _ = l2i[CAMERAS.index("CAM_FRONT")] @ p
    np.testing.assert_allclose([u / z, v / z, z], [cx * 400 / 1600, cy * 224 / 900, 20.0], atol=1e-6)
    assert calib.differences(rig_calibration((400, 224))) == []
    assert calib.differences(rig_calibration((192, 112)))[0] == "CAM_FRONT is 400x224 here, 192x112 there"


def test_scene_renderer_draws_after_the_raster_and_frame_boxes_keep_130_m():
    """render_setup: one colour tint per agent, drawn after the ground texture, the same for any
    channel subset; frame_boxes keeps the agents within 130 m of the lidar, in order."""
    from coirl.datamodules.synth.render_setup import BOX_RANGE, JPEG_QUALITY, frame_boxes, scene_renderer
    from coirl.datamodules.synth.rig import CAMERA_MOUNTS

    world = build_world(np.random.default_rng(0), CITIES["boston-seaport"], "left", (2000.0, 2000.0), 0.3, 120.0, 150.0)
    cats = ["vehicle.car", "human.pedestrian.adult", "vehicle.car"]
    sr = scene_renderer(world, 5, (64, 36), cats)
    assert sr.channels == tuple(CAMERA_MOUNTS) and len(sr.colours) == 3
    front = scene_renderer(world, 5, (64, 36), cats, channels=("CAM_FRONT",))
    assert front.channels == ("CAM_FRONT",) and front.colours == sr.colours
    assert np.array_equal(front.raster.img, sr.raster.img)
    for cat, col in zip(cats, sr.colours):  # tint in [0.8, 1.15], clipped at 255
        assert all(int(c * 0.8) <= k <= min(255, int(c * 1.15)) for c, k in zip(CLASS_COLOURS[cat], col)), (cat, col)
    assert sr.colours[0] != sr.colours[2]
    assert scene_renderer(world, 6, (64, 36), cats).colours != sr.colours  # the scene's seed draws them
    car, ped = (4.6, 1.9, 1.65), (0.7, 0.65, 1.75)
    agents = [(0, 2100.0, 2000.0, 0.5, car), (2, 2000.0, 2130.5, 0.0, car), (1, 1871.0, 2000.0, 0.0, ped)]
    boxes = frame_boxes(agents, sr.colours, (2000.0, 2000.0))
    assert boxes == [{"x": 2100.0, "y": 2000.0, "yaw": 0.5, "length": 4.6, "width": 1.9, "height": 1.65, "colour": sr.colours[0]},
                     {"x": 1871.0, "y": 2000.0, "yaw": 0.0, "length": 0.7, "width": 0.65, "height": 1.75, "colour": sr.colours[1]}]
    assert (BOX_RANGE, JPEG_QUALITY) == (130.0, 90)
