"""NuScenesDataModule: schema conformance, splits, cities, token files, past frames, lidar2img."""

from __future__ import annotations

import pytest
import torch

from coirl.datamodules import DataError, NuScenesDataModule, check_batch, collate
from coirl.datamodules.nuscenes import IMAGENET_MEAN, IMAGENET_STD, ImageStore
from coirl.datamodules.schema import AGENT_HUMAN, AGENT_OTHER, AGENT_VEHICLE, CAMERAS
from tests.nusc_fixtures import CAM_COLOURS, build_fixture, straight_scene

VERSION = "v1.0-fixture"
SIZE = (80, 48)  # from 160 x 90: non-uniform scale 0.5 x 0.5333


def agents_scene() -> dict:
    boxes = lambda x, y: {i: (5.0 * i + x, y, 0.0) for i in range(6)}  # noqa: E731
    agents = [
        {"category": "vehicle.car", "boxes": boxes(10.0, 3.0)},                       # eval: in range
        {"category": "vehicle.truck", "boxes": boxes(10.0, -20.0)},                   # |x| = 20 > 15
        {"category": "human.pedestrian.adult", "boxes": boxes(5.0, 1.0), "num_lidar_pts": 0},  # no points
        {"category": "movable_object.barrier", "boxes": boxes(8.0, -2.0)},            # not vehicle / human
        {"category": "human.pedestrian.child", "boxes": boxes(20.0, -4.0), "num_lidar_pts": 0,
         "num_radar_pts": 1},                                                          # eval via radar pts
    ]
    return straight_scene("scene-0001", 6, agents=agents)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("dm")
    scenes = [agents_scene(), straight_scene("scene-0002", 8),
              straight_scene("scene-0003", 4, location="boston-seaport"),
              straight_scene("scene-0004", 4, location="singapore-queenstown")]
    splits = {"train": ["scene-0001", "scene-0002", "scene-0003", "scene-0004"],
              "val": ["scene-0002", "scene-0003"], "cross": ["scene-0001", "scene-0003", "scene-0004"]}
    build_fixture(r, scenes, version=VERSION, splits=splits, cam_pose_forward=1.0)
    return r


def make_dm(root, **kw) -> NuScenesDataModule:
    args = dict(dataroot=str(root), version=VERSION, image_size=SIZE, batch_size=4, prepare_workers=0)
    args.update(kw)
    dm = NuScenesDataModule(**args)
    dm.prepare_data()
    return dm


def test_batches_match_schema(root):
    dm = make_dm(root)
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    assert sum(len(b["token"]) for b in batches) == 6 + 8 + 4 + 4
    for b in batches + list(dm.val_dataloader()):
        check_batch(b, num_past_frames=0)
    b = batches[0]
    assert "img_past" not in b and b["img"].shape == (4, 6, 3, SIZE[1], SIZE[0])
    b2 = dict(b, agent_cls=b["agent_cls"].int())
    with pytest.raises(ValueError, match="agent_cls"):
        check_batch(b2)
    with pytest.raises(ValueError, match="unexpected keys"):
        check_batch(dict(b, extra=torch.zeros(1)))


def test_images_normalised_per_view_and_cached(root):
    dm = make_dm(root)
    ds = dm.val_dataset()
    x = ds[0]["img"]
    for v in range(len(CAMERAS)):
        want = (torch.tensor(CAM_COLOURS[v]) / 255.0 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
        torch.testing.assert_close(x[v].mean((1, 2)), want, atol=1e-4, rtol=0)
    store = ds.store
    assert isinstance(store, ImageStore) and store.path.exists()
    i = int(ds.indices[0])
    assert store._flags[i] == 1
    torch.testing.assert_close(ds[0]["img"], x)  # second read from the memmap
    nocache = make_dm(root, image_cache=False).val_dataset()
    assert nocache.store is None
    torch.testing.assert_close(nocache[0]["img"], x)


def test_agents_eval_mask_and_padding(root):
    dm = make_dm(root, batch_size=2)
    ds = dm.train_dataset()
    s = ds[0]  # scene-0001 keyframe 0
    cls = s["agent_cls"].tolist()
    assert sorted(cls) == sorted([AGENT_VEHICLE, AGENT_VEHICLE, AGENT_HUMAN, AGENT_OTHER, AGENT_HUMAN])
    by_xy = {(round(float(b[0]), 3), round(float(b[1]), 3)): bool(m)
             for b, m in zip(s["agent_boxes"], s["agent_eval_mask"])}
    # lidar y = global x (forward); lidar x = -global y (right)
    assert by_xy == {(-3.0, 10.0): True, (20.0, 10.0): False, (-1.0, 5.0): False, (2.0, 8.0): False,
                     (4.0, 20.0): True}
    assert s["agent_num_pts"].tolist()[cls.index(AGENT_OTHER)] == 10
    near = make_dm(root, max_agents=2).train_dataset()[0]
    assert sorted(round(float(v), 3) for v in near["agent_boxes"][:, 1]) == [5.0, 8.0]
    empty = ds[6]  # scene-0002: no agents
    batch = collate([empty, s])
    check_batch(batch)
    assert batch["agent_valid"].sum(1).tolist() == [0, 5]
    only_empty = collate([empty])
    assert only_empty["agent_boxes"].shape == (1, 1, 5) and not only_empty["agent_valid"].any()


def test_city_filter_split_errors_and_token_file(root, tmp_path):
    dm = make_dm(root, train_split="cross", train_cities=["singapore"], test_split="cross",
                 test_cities=["boston-seaport"])
    tr, te = dm.train_dataset(), dm.test_dataset()
    assert {ds_loc for ds_loc in (tr[k]["location"] for k in range(len(tr)))} == {"singapore-onenorth",
                                                                                  "singapore-queenstown"}
    assert len(tr) == 6 + 4 and len(te) == 4 and te[0]["scene"] == "scene-0003"
    with pytest.raises(DataError, match=r"--data.train_split 'nope' unknown; available: .*cross.*mini_train"):
        make_dm(root, train_split="nope").train_dataset()
    with pytest.raises(DataError, match="selects no samples"):
        make_dm(root, train_split="val", train_cities=["singapore-queenstown"]).train_dataset()
    val = make_dm(root).val_dataset()
    toks = [val.cache.meta["tokens"][int(i)] for i in val.indices]
    f = tmp_path / "tokens.txt"
    f.write_text(f"{toks[5]}\n\n{toks[1]}\n")
    sub = make_dm(root, token_file=str(f)).test_dataset()
    assert [sub[k]["token"] for k in range(len(sub))] == [toks[1], toks[5]]
    f.write_text(f"{toks[1]}\nnot-a-token\n")
    with pytest.raises(DataError, match=rf"token file {f}: token not-a-token is not a sample"):
        make_dm(root, token_file=str(f)).test_dataset()


def test_past_frames_and_prev(root):
    dm = make_dm(root, num_past_frames=2, train_split="val")
    ds = dm.train_dataset()
    first = int(ds.indices[0])  # scene-0002 keyframe 0
    assert ds.past_indices(first) == [first, first]
    assert ds.past_indices(first + 3) == [first + 2, first + 1]
    assert ds.past_indices(first + 1) == [first, first]
    b = collate([ds[0], ds[3]])
    check_batch(b, num_past_frames=2)
    assert b["img_past"].shape == (2, 2, 6, 3, SIZE[1], SIZE[0])
    assert b["img_prev_past"].shape == (2, 2, 6, 3, SIZE[1], SIZE[0])
    # sample 3's past is keyframes 2, 1; its T-3 (keyframe 0) has only itself as past
    torch.testing.assert_close(b["img_past"][1, 0], ds[2]["img"])
    torch.testing.assert_close(b["img_past"][1, 1], ds[1]["img"])
    torch.testing.assert_close(b["img_prev"][1], ds[0]["img"])
    torch.testing.assert_close(b["img_prev_past"][1, 0], ds[0]["img"])
    torch.testing.assert_close(b["img_prev_past"][1, 1], ds[0]["img"])
    assert b["has_prev"].tolist() == [False, True]
    torch.testing.assert_close(b["lidar2img_prev"][1], ds[0]["lidar2img"])
    torch.testing.assert_close(b["lidar2img_prev"][0], b["lidar2img"][0])
    torch.testing.assert_close(b["ego_fut_trajs_prev"][1], ds[0]["ego_fut_trajs"])
    torch.testing.assert_close(b["ego_fut_masks_prev"][1], ds[0]["ego_fut_masks"])  # T-3's supervision
    torch.testing.assert_close(b["ego_fut_masks_prev"][0], b["ego_fut_masks"][0])  # scene start: T-3 := T


def test_lidar2img_projects_known_point_after_resize(root):
    ds = make_dm(root).train_dataset()
    m = ds[0]["lidar2img"][0].double()  # CAM_FRONT of scene-0001 keyframe 0
    p = m @ torch.tensor([0.0, 10.0, 0.0, 1.0], dtype=torch.float64)
    u, v = float(p[0] / p[2]), float(p[1] / p[2])
    # lidar (0, 10, 0) = ego (10, 0, 1.8); camera ego pose 1 m ahead, camera at ego (1.5, 0, 1.5):
    # depth 7.5, cam y = -0.3 -> (80, 45 - 100 * 0.3 / 7.5) = (80, 41) at 160 x 90 -> scaled to 80 x 48
    assert abs(u - 40.0) < 1e-4 and abs(v - 41.0 * 48 / 90) < 1e-4
    assert abs(float(p[2]) - 7.5) < 1e-4


def test_crop_top_drops_sky_rows_and_keeps_every_pixel_ray(root):
    """``crop_top`` rows leave the top of each view; ``lidar2img`` moves the same point up by as
    many rows, and the kept pixels are the uncropped view's lower rows, byte for byte."""
    full = make_dm(root).train_dataset()[0]
    crop = make_dm(root, crop_top=20).train_dataset()[0]
    assert crop["img"].shape == (6, 3, SIZE[1] - 20, SIZE[0])
    assert torch.equal(crop["img"], full["img"][:, :, 20:]) and torch.equal(crop["img_prev"], full["img_prev"][:, :, 20:])
    pt = torch.tensor([[0.0, 10.0, 0.0, 1.0], [3.0, 25.0, -1.5, 1.0]], dtype=torch.float64)
    for m_full, m_crop in zip(full["lidar2img"].double(), crop["lidar2img"].double()):
        p, q = pt @ m_full.T, pt @ m_crop.T
        assert torch.allclose(q[:, 0] / q[:, 2], p[:, 0] / p[:, 2], atol=1e-4)
        assert torch.allclose(q[:, 1] / q[:, 2], p[:, 1] / p[:, 2] - 20.0, atol=1e-4)
        assert torch.allclose(q[:, 2], p[:, 2])
    with pytest.raises(DataError, match="--data.crop_top"):
        make_dm(root, crop_top=SIZE[1])


def test_mean_trajectory_per_command_and_loader_order(root):
    dm = make_dm(root, batch_size=3)
    mean = dm.mean_trajectory_per_command()
    assert mean.shape == (3, 6, 2)
    torch.testing.assert_close(mean, torch.tensor([[0.0, 5.0]]).expand(3, 6, 2).contiguous(), atol=1e-5, rtol=0)
    dm.setup("fit")
    val_tokens = [t for b in dm.val_dataloader() for t in b["token"]]
    assert val_tokens == [dm.val_dataset()[k]["token"] for k in range(len(dm.val_dataset()))]
    a = [t for b in dm.train_dataloader() for t in b["token"]]
    b = [t for b in make_dm(root, batch_size=3).train_dataloader() for t in b["token"]]
    assert a == b and sorted(a) == sorted(dm.train_dataset().cache.meta["tokens"][i]
                                          for i in dm.train_dataset().indices)


def test_augment_changes_train_images_only(root):
    dm = make_dm(root, augment=True)
    torch.manual_seed(0)
    x1 = dm.train_dataset()[0]["img"]
    torch.manual_seed(0)
    x2 = dm.train_dataset()[0]["img"]
    clean = make_dm(root).train_dataset()[0]["img"]
    torch.testing.assert_close(x1, x2)
    assert (x1 - clean).abs().max() > 1e-3
    torch.testing.assert_close(dm.val_dataset()[0]["img"], make_dm(root).val_dataset()[0]["img"])


def test_empty_dataroot_without_synthesize(tmp_path):
    dm = NuScenesDataModule(dataroot=str(tmp_path / "none"), version=VERSION)
    with pytest.raises(DataError) as e:
        dm.prepare_data()
    msg = str(e.value)
    assert str(tmp_path / "none") in msg and "--data.synthesize true" in msg and "\n" not in msg


def test_prepare_data_synthesizes_only_when_missing(tmp_path, monkeypatch):
    import coirl.datamodules.synth as synth

    calls = []

    def fake_synthesize(out, preset="demo", seed=0, version="v1.0-synth", **kw):
        calls.append((str(out), preset, seed, version))
        build_fixture(out, [straight_scene("scene-0001", 8)], version=version)
        return out

    monkeypatch.setattr(synth, "synthesize", fake_synthesize)
    root = tmp_path / "world"
    dm = NuScenesDataModule(dataroot=str(root), version="v1.0-synth", synthesize=True, synth_preset="bench",
                            synth_seed=3, image_size=SIZE, prepare_workers=0)
    dm.prepare_data()
    dm.prepare_data()
    assert calls == [(str(root), "bench", 3, "v1.0-synth")]
    dm.setup("fit")
    check_batch(next(iter(dm.train_dataloader())))
    assert (root / "cache").is_dir() and len(dm.train_dataset()) == 8


def test_holdout_scenes_split_the_train_split(root):
    import numpy as np

    full = make_dm(root)
    dm = make_dm(root, holdout_scenes=1)
    cache = dm._load()
    scene = lambda idx: sorted({cache.meta["scenes"][s] for s in cache.arrays["scene_idx"][idx]})  # noqa: E731
    # 4 train scenes, 1 held out at position (2j + 1) * 4 // 2 = 2
    assert scene(dm.indices("holdout")) == ["scene-0003"]
    assert scene(dm.indices("train")) == ["scene-0001", "scene-0002", "scene-0004"]
    assert scene(make_dm(root, holdout_scenes=2).indices("holdout")) == ["scene-0002", "scene-0004"]
    assert sorted([*dm.indices("train"), *dm.indices("holdout")]) == sorted(full.indices("train"))
    assert len(dm.train_dataset()) == 6 + 8 + 4 and len(dm.dataset("holdout")) == 4
    # the mean-trajectory baseline is the mean of the samples trained on
    a = cache.arrays
    idx = dm.indices("train")
    idx = idx[a["fut_valid"][idx]]
    table = dm.mean_trajectory_per_command().numpy()
    for c in np.unique(a["cmd"][idx]):
        assert np.allclose(table[c], a["ego_fut_trajs"][idx][a["cmd"][idx] == c].mean(0), atol=1e-6)
    shards = [[t for b in dm.holdout_dataloader(r, 2) for t in b["token"]] for r in range(2)]
    assert [len(sh) for sh in shards] == [2, 2]
    assert set(shards[0] + shards[1]) == {cache.meta["tokens"][i] for i in dm.indices("holdout")}
    with pytest.raises(DataError, match="holdout_scenes=4 must be smaller"):
        make_dm(root, holdout_scenes=4).indices("train")
    with pytest.raises(DataError, match="holdout_scenes must be >= 0"):
        make_dm(root, holdout_scenes=-1)
    with pytest.raises(DataError, match="holdout set is empty"):
        full.indices("holdout")


def test_train_slice_is_a_second_val_loader_of_trained_scenes(root):
    """--data.train_slice_scenes: evenly spaced scenes among those trained on (held-out ones
    excluded), served as the second validation loader."""
    dm = make_dm(root, holdout_scenes=1, train_slice_scenes=2)
    cache = dm._load()
    scene = lambda idx: sorted({cache.meta["scenes"][s] for s in cache.arrays["scene_idx"][idx]})  # noqa: E731
    # trained scenes 1, 2, 4 (3 is held out); 2 of 3 at positions (2j + 1) * 3 // 4 = 0, 2
    assert scene(dm.indices("train_slice")) == ["scene-0001", "scene-0004"]
    assert set(dm.indices("train_slice")) <= set(dm.indices("train"))
    loaders = dm.val_dataloader()
    assert isinstance(loaders, list) and len(loaders) == 2
    assert {t for b in loaders[1] for t in b["token"]} == {cache.meta["tokens"][i] for i in dm.indices("train_slice")}
    assert not isinstance(make_dm(root).val_dataloader(), list)
    with pytest.raises(DataError, match="train_slice_scenes=3 must be smaller"):
        make_dm(root, holdout_scenes=1, train_slice_scenes=3).indices("train_slice")
    with pytest.raises(DataError, match="train_slice_scenes must be >= 0"):
        make_dm(root, train_slice_scenes=-1)
