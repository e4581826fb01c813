"""prepare(): VAD rules on hand-built pose chains, the cache, and the error messages."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from coirl.datamodules.cache import DataError, load_cache
from coirl.datamodules.prepare import ego_offsets, expected_settings, prepare
from coirl.datamodules.schema import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT
from tests.nusc_fixtures import build_fixture, straight_scene

VERSION = "v1.0-fixture"


def cmd_scene(name: str, last_y: float) -> dict:
    """Ego along global +x, 2 m per keyframe; the 7th keyframe (T+6 of the first) offset to global y."""
    poses = [(2.0 * i, 0.0, 0.0) for i in range(6)] + [(12.0, last_y, 0.0)]
    return {"name": name, "poses": poses}


def rotated_scene() -> dict:
    """Ego at (100, 50) heading global +y, 5 m per keyframe; agents with chosen tracks."""
    poses = [(100.0, 50.0 + 5.0 * i, np.pi / 2) for i in range(5)]
    agents = [
        # global (97, 60) heading global +x -> lidar (-3, 10), yaw 0; chain ends after keyframe 2
        {"category": "vehicle.car", "boxes": {0: (97.0, 60.0, 0.0), 1: (98.0, 60.0, 0.0), 2: (99.0, 60.0, 0.0)},
         "size_wlh": (2.0, 4.5, 1.6), "num_lidar_pts": 3, "num_radar_pts": 2},
        # a pedestrian with a gap: keyframes 0, 1, then 3 (the chain's keyframe 2 is missing)
        {"category": "human.pedestrian.adult", "boxes": {0: (104.0, 50.0, np.pi / 2), 1: (104.0, 51.0, np.pi / 2),
                                                         3: (104.0, 53.0, np.pi / 2)},
         "size_wlh": (0.6, 0.8, 1.7)},
    ]
    return {"name": "scene-0020", "poses": poses, "agents": agents}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc")
    scenes = [cmd_scene("scene-0001", -2.0), cmd_scene("scene-0002", -1.99), cmd_scene("scene-0003", 2.0),
              straight_scene("scene-0010", 8), rotated_scene()]
    build_fixture(root, scenes, version=VERSION)
    path = prepare(root, VERSION, root / "cache", num_workers=0, progress=False)
    cache = load_cache(path)
    first = {}
    for i, tok in enumerate(cache.meta["tokens"]):
        name = cache.meta["scenes"][cache.arrays["scene_idx"][i]]
        first.setdefault(name, i)
    return root, path, cache, first


def test_command_thresholds_at_exactly_2m(world):
    _, _, cache, first = world
    a = cache.arrays
    for scene, cmd, last_x in [("scene-0001", CMD_RIGHT, 2.0), ("scene-0002", CMD_STRAIGHT, 1.99),
                               ("scene-0003", CMD_LEFT, -2.0)]:
        i = first[scene]
        assert a["fut_valid"][i]
        np.testing.assert_allclose(a["ego_fut_trajs"][i].sum(0), [last_x, 12.0], atol=1e-9)
        np.testing.assert_allclose(a["ego_fut_trajs"][i][-1], [last_x, 2.0], atol=1e-9)
        assert a["cmd"][i] == cmd, scene


def test_future_padding_and_masks_at_scene_end(world):
    _, _, cache, first = world
    a, i0 = cache.arrays, first["scene-0010"]  # 8 keyframes, 5 m apart, straight ahead
    last, third_last = i0 + 7, i0 + 5
    assert a["ego_fut_masks"][last].tolist() == [0.0] * 6
    np.testing.assert_allclose(a["ego_fut_trajs"][last], 0.0, atol=1e-9)
    assert a["ego_fut_masks"][third_last].tolist() == [1, 1, 0, 0, 0, 0]
    np.testing.assert_allclose(a["ego_fut_trajs"][third_last], [[0, 5], [0, 5], [0, 0], [0, 0], [0, 0], [0, 0]],
                               atol=1e-9)
    assert a["fut_valid"][i0 : i0 + 8].tolist() == [True, True] + [False] * 6
    assert a["cmd"][last] == CMD_STRAIGHT


def test_history_offsets_oldest_first(world):
    _, _, cache, first = world
    a, i0 = cache.arrays, first["scene-0010"]
    np.testing.assert_allclose(a["ego_his_trajs"][i0], 0.0, atol=1e-9)
    assert a["ego_his_masks"][i0].tolist() == [0, 0]
    np.testing.assert_allclose(a["ego_his_trajs"][i0 + 1], [[0, 0], [0, 5]], atol=1e-9)
    assert a["ego_his_masks"][i0 + 1].tolist() == [0, 1]
    np.testing.assert_allclose(a["ego_his_trajs"][i0 + 4], [[0, 5], [0, 5]], atol=1e-9)
    assert a["ego_his_masks"][i0 + 4].tolist() == [1, 1]


def test_prev_keyframe_at_scene_start(world):
    _, _, cache, first = world
    a, i0 = cache.arrays, first["scene-0010"]
    assert a["has_prev"][i0 : i0 + 5].tolist() == [False, False, False, True, True]
    assert a["prev3_idx"][i0 : i0 + 5].tolist() == [i0, i0 + 1, i0 + 2, i0, i0 + 1]
    assert a["prev_idx"][i0] == -1 and a["prev_idx"][i0 + 1] == i0


def test_agent_box_in_lidar_frame_and_future_mask(world):
    _, _, cache, first = world
    i = first["scene-0020"]
    boxes, cats = cache.rows("agent_boxes", i), cache.rows("agent_category", i)
    names = [cache.meta["categories"][c] for c in cats]
    car = names.index("vehicle.car")
    np.testing.assert_allclose(boxes[car], [-3.0, 10.0, 4.5, 2.0, 0.0], atol=1e-6)
    assert cache.rows("agent_num_pts", i)[car] == 5
    fut, fmask = cache.rows("agent_fut_boxes", i)[car], cache.rows("agent_fut_masks", i)[car]
    assert fmask.tolist() == [1, 1, 0, 0, 0, 0]
    np.testing.assert_allclose(fut[:2, :2], [[-2.0, 10.0], [-1.0, 10.0]], atol=1e-6)
    np.testing.assert_allclose(fut[2:, :2], [[-1.0, 10.0]] * 4, atol=1e-6)  # padded with the last valid box
    ped = names.index("human.pedestrian.adult")
    # global (104, 50) heading +y with the ego at (100, 50) heading +y: 4 m to the right, yaw pi/2
    np.testing.assert_allclose(boxes[ped], [4.0, 0.0, 0.8, 0.6, np.pi / 2], atol=1e-6)
    assert cache.rows("agent_fut_masks", i)[ped].tolist() == [1, 0, 0, 0, 0, 0]  # gap at keyframe 2


def test_drivable_polygon_and_raster(world):
    _, _, cache, first = world
    i = first["scene-0010"]  # ego on the road |y_global| <= 5 heading +x: lidar |x| <= 5
    bev = cache.drivable_bev(i)
    assert bev.shape == (200, 200) and bev.sum() == 20 * 200
    assert bev[:, 90:110].all() and not bev[:, :90].any() and not bev[:, 110:].any()
    pts = cache.rows("mappt_xy", i)
    np.testing.assert_allclose(np.sort(np.unique(np.round(pts[:, 0], 6))), [-5.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(np.sort(np.unique(np.round(pts[:, 1], 6))), [-50.0, 50.0], atol=1e-6)
    assert not cache.arrays["map_fallback"][i]
    j = first["scene-0020"]  # ego at global y=50 heading +y: the road is behind, 45..55 m away
    bev_j = cache.drivable_bev(j)
    assert bev_j[:, :].sum() == 200 * 10 and bev_j[190:, :].all()


def test_cache_reused_rebuilt_and_tamper_detected(world, tmp_path):
    root, path, _, _ = world
    out = tmp_path / "c"
    p1 = prepare(root, VERSION, out, num_workers=0, progress=False)
    stamp = (p1 / "settings.json").stat().st_mtime_ns
    assert prepare(root, VERSION, out, num_workers=0, progress=False) == p1
    assert (p1 / "settings.json").stat().st_mtime_ns == stamp
    p2 = prepare(root, VERSION, out, num_workers=0, progress=False, agent_range=30.0)
    assert p2 != p1 and p2.parent == p1.parent and p2.name.startswith(VERSION + "-")
    assert sorted(x.name for x in out.iterdir()) == sorted([p1.name, p2.name])  # no temp dirs left
    with pytest.raises(DataError, match=r"setting 'prepare' is .* in the cache but"):
        load_cache(p2, expected_settings(root, VERSION))
    s = json.loads((p2 / "settings.json").read_text())
    s["prepare"]["agent_range"] = 60.0
    (p2 / "settings.json").write_text(json.dumps(s))
    with pytest.raises(DataError) as e:
        load_cache(p2)
    msg = str(e.value)
    assert str(p2 / "settings.json") in msg and "do not match the cache hash" in msg and "\n" not in msg


def test_data_change_gives_new_cache_and_parallel_equals_serial(world, tmp_path):
    root, _, cache, _ = world
    data = tmp_path / "copy"
    shutil.copytree(root, data, ignore=shutil.ignore_patterns("cache"))
    p_par = prepare(data, VERSION, data / "cache", num_workers=2, progress=False)
    par = load_cache(p_par)
    assert par.meta["tokens"] == cache.meta["tokens"]
    for k, v in cache.arrays.items():
        np.testing.assert_array_equal(par.arrays[k], v, err_msg=k)
    np.testing.assert_array_equal(np.asarray(par.bev_packed), np.asarray(cache.bev_packed))
    st = (data / VERSION / "scene.json").stat()
    os.utime(data / VERSION / "scene.json", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert prepare(data, VERSION, data / "cache", num_workers=0, progress=False) != p_par


def _one_line_error(fn) -> str:
    with pytest.raises(DataError) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_errors_name_the_path(tmp_path):
    root = tmp_path / "d"
    build_fixture(root, [straight_scene("scene-0001", 3)], version=VERSION)
    msg = _one_line_error(lambda: prepare(root, "v1.0-mini", tmp_path / "c", progress=False))
    assert f"no {root / 'v1.0-mini'}" in msg and "versions present" in msg and VERSION in msg
    img = root / "samples" / "CAM_BACK" / "scene-0001_1.jpg"
    img.unlink()
    msg = _one_line_error(lambda: prepare(root, VERSION, tmp_path / "c", num_workers=0, progress=False))
    assert msg == f"image file {img} not found"
    (root / VERSION / "sample_annotation.json").unlink()
    msg = _one_line_error(lambda: prepare(root, VERSION, tmp_path / "c", progress=False))
    assert msg == f"{root / VERSION / 'sample_annotation.json'} not found"
    empty = tmp_path / "empty"
    empty.mkdir()
    msg = _one_line_error(lambda: prepare(empty, VERSION, tmp_path / "c", progress=False))
    assert str(empty) in msg and "--data.synthesize true" in msg


def test_missing_map_expansion_names_the_file(tmp_path):
    root = tmp_path / "nomap"
    build_fixture(root, [straight_scene("scene-0001", 2)], version=VERSION, write_map=False)
    msg = _one_line_error(lambda: prepare(root, VERSION, tmp_path / "c", num_workers=0, progress=False))
    assert str(root / "maps" / "expansion" / "singapore-onenorth.json") in msg


def test_ego_offsets_future_history_and_command():
    """ego_offsets (the cache's rule, and the closed loop's): 8 keyframes 2 m apart along y, drifting
    right from the 5th. First keyframe: no history, a full future that ends 2.5 m right (command
    right). 6th keyframe: history of two 2 m-ish steps, future padded after 2 steps (masks 0)."""
    track = np.array([[0.0, 2.0 * i] for i in range(5)] + [[1.0, 9.5], [2.5, 11.0], [4.5, 12.0]])
    first = ego_offsets(track - track[0], 0)
    np.testing.assert_array_equal(first["ego_fut_trajs"], [[0, 2], [0, 2], [0, 2], [0, 2], [1, 1.5], [1.5, 1.5]])
    assert first["ego_fut_masks"].tolist() == [1.0] * 6 and first["fut_valid"] and first["cmd"] == CMD_RIGHT
    assert first["ego_his_trajs"].tolist() == [[0.0, 0.0], [0.0, 0.0]] and first["ego_his_masks"].tolist() == [0.0, 0.0]
    sixth = ego_offsets(track - track[5], 5)
    np.testing.assert_array_equal(sixth["ego_his_trajs"], [[0, 2], [1, 1.5]])
    assert sixth["ego_his_masks"].tolist() == [1.0, 1.0]
    np.testing.assert_array_equal(sixth["ego_fut_trajs"], [[1.5, 1.5], [2, 1], [0, 0], [0, 0], [0, 0], [0, 0]])
    assert sixth["ego_fut_masks"].tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0] and not sixth["fut_valid"]
    assert sixth["cmd"] == CMD_RIGHT  # the last (padded) position is 3.5 m right
    second = ego_offsets(track - track[1], 1)  # one step of history: the older end repeats, mask 0
    assert second["ego_his_trajs"].tolist() == [[0.0, 0.0], [0.0, 2.0]] and second["ego_his_masks"].tolist() == [0.0, 1.0]
    straight = ego_offsets(np.array([[0.0, 2.0 * i] for i in range(8)]), 0)
    assert straight["cmd"] == CMD_STRAIGHT
