"""Train-time augmentation: the release's GridMask and photometric distortion, train split only."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from coirl.datamodules import NuScenesDataModule
from coirl.datamodules.augment import (GridMask, PhotometricDistortion, grid_mask_pattern, hsv_to_rgb,
                                       rgb_to_hsv)
from coirl.datamodules.nuscenes import ImageStore
from tests.conftest import REPO
from tests.nusc_fixtures import build_fixture, straight_scene

VERSION = "v1.0-fixture"
SIZE = (40, 24)


def release_grid_mask(h: int, w: int, d: int, st_h: int, st_w: int, ratio: float = 0.5, mode: int = 1) -> np.ndarray:
    """The release's GridMask.forward loops for given draws (use_h = use_w = True, no rotation)."""
    hh, ww = int(1.5 * h), int(1.5 * w)
    length = min(max(int(d * ratio + 0.5), 1), d - 1)
    mask = np.ones((hh, ww), np.float32)
    for i in range(hh // d):
        s = d * i + st_h
        mask[s:min(s + length, hh), :] *= 0
    for i in range(ww // d):
        s = d * i + st_w
        mask[:, s:min(s + length, ww)] *= 0
    mask = mask[(hh - h) // 2:(hh - h) // 2 + h, (ww - w) // 2:(ww - w) // 2 + w]
    return 1 - mask if mode == 1 else mask


@pytest.mark.parametrize("h,w,d,st_h,st_w", [(24, 40, 2, 0, 1), (24, 40, 7, 3, 6), (36, 64, 23, 22, 0), (9, 5, 4, 1, 2),
                                              (24, 40, 13, 1, 2)])  # no stripe past hh // d (row 27)
@pytest.mark.parametrize("mode", [0, 1])
def test_grid_mask_pattern_is_the_releases(h, w, d, st_h, st_w, mode):
    ours = grid_mask_pattern(h, w, d, st_h, st_w, mode=mode)
    assert ours.shape == (h, w)
    np.testing.assert_array_equal(ours.numpy(), release_grid_mask(h, w, d, st_h, st_w, mode=mode))


def test_grid_mask_drops_a_quarter_in_squares():
    mask = grid_mask_pattern(200, 200, 20, 3, 7)  # l = 10: 10 x 10 squares of every 20 x 20 cell
    assert float(1 - mask.mean()) == pytest.approx(0.25, abs=0.01)
    dropped_rows = (mask == 0).any(1).nonzero().flatten()
    assert (mask[dropped_rows[0]] == 0).sum() == 100  # 10 squares of width 10 on that row


def test_grid_mask_probability_and_fixed_rng():
    gm = GridMask(0.7)
    gen = torch.Generator().manual_seed(0)
    draws = [gm.draw(24, 40, gen) for _ in range(400)]
    assert 0.63 <= sum(m is not None for m in draws) / 400 <= 0.77
    masks = [m for m in draws if m is not None]
    assert all(set(m.unique().tolist()) <= {0.0, 1.0} for m in masks)
    assert 0.15 < float(1 - torch.stack(masks).mean()) < 0.35  # ~25% zeroed on average
    regen = torch.Generator().manual_seed(0)
    for m in draws[:50]:  # the same seed replays the same masks
        again = gm.draw(24, 40, regen)
        assert (m is None and again is None) or torch.equal(m, again)
    assert GridMask(0.0).draw(24, 40) is None and GridMask(1.0).draw(24, 40) is not None
    with pytest.raises(ValueError, match="grid_mask_prob"):
        GridMask(1.5)


def test_hsv_conversions_match_opencv_float_formulas():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(0)
    img = rng.uniform(-40, 420, (17, 19, 3)).astype(np.float32)  # out of range too: the release never clips
    ref = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    ours = rgb_to_hsv(torch.from_numpy(img).permute(2, 0, 1)).permute(1, 2, 0).numpy()
    np.testing.assert_allclose(ours, ref, atol=1e-3, rtol=0)
    ref[..., 1] *= 1.4
    ref[..., 0] = (ref[..., 0] + 15.0) % 360.0
    back = hsv_to_rgb(torch.from_numpy(ref).permute(2, 0, 1)).permute(1, 2, 0).numpy()
    np.testing.assert_allclose(back, cv2.cvtColor(ref, cv2.COLOR_HSV2RGB), atol=1e-3, rtol=0)


def _only(*on: int) -> torch.Tensor:
    sw = torch.zeros(7, dtype=torch.bool)
    sw[list(on)] = True
    return sw


@pytest.fixture
def views() -> torch.Tensor:
    return torch.rand(64, 3, 4, 5, generator=torch.Generator().manual_seed(0)) * 200 + 20  # [V, 3, H, W] 0-255


def test_photometric_switches_off_is_identity_and_switches_are_fair(views):
    pd = PhotometricDistortion()
    torch.testing.assert_close(pd(views, _only()), views, atol=1e-3, rtol=0)
    sw = torch.stack([pd.draw_switches(torch.Generator().manual_seed(s)) for s in range(400)]).float()
    assert sw.shape == (400, 7) and ((sw.mean(0) - 0.5).abs() < 0.08).all()


def test_photometric_brightness_and_contrast_bounds(views):
    pd, gen = PhotometricDistortion(), torch.Generator().manual_seed(1)
    delta = pd(views, _only(0), gen) - views
    per_view = delta.flatten(1)
    assert torch.allclose(per_view, per_view[:, :1].expand_as(per_view), atol=1e-3)  # one shift per view
    assert (per_view.abs() <= 32.0 + 1e-3).all() and per_view[:, 0].unique().numel() == 64
    for switches in (_only(1, 2), _only(5)):  # contrast before (switch 1 on) or after the HSV part
        ratio = (pd(views, switches, gen) / views).flatten(1)
        assert torch.allclose(ratio, ratio[:, :1].expand_as(ratio), atol=1e-4)
        assert ((ratio >= 0.5 - 1e-4) & (ratio <= 1.5 + 1e-4)).all()
    torch.testing.assert_close(pd(views, _only(2)), views, atol=1e-3, rtol=0)  # contrast-first gate off
    torch.testing.assert_close(pd(views, _only(1, 5)), views, atol=1e-3, rtol=0)  # contrast-last gate off


def test_photometric_saturation_hue_and_swap_bounds(views):
    pd, gen = PhotometricDistortion(), torch.Generator().manual_seed(2)
    before = rgb_to_hsv(views)
    sat = rgb_to_hsv(pd(views, _only(3), gen))
    ratio = (sat[:, 1] / before[:, 1]).flatten(1)
    assert ((ratio >= 0.5 - 1e-3) & (ratio <= 1.5 + 1e-3)).all()
    torch.testing.assert_close(sat[:, 2], before[:, 2], atol=1e-2, rtol=0)
    hue = rgb_to_hsv(pd(views, _only(4), gen))
    shift = torch.remainder(hue[:, 0] - before[:, 0] + 180.0, 360.0) - 180.0
    assert (shift.abs() <= 18.0 + 1e-2).all() and shift.abs().max() > 1.0
    torch.testing.assert_close(hue[:, 1:], before[:, 1:], atol=1e-2, rtol=1e-3)
    swapped = pd(views, _only(6), gen)
    for v in range(len(views)):
        perm = [int((swapped[v, c:c + 1] - views[v]).abs().flatten(1).amax(1).argmin()) for c in range(3)]
        assert sorted(perm) == [0, 1, 2]
        torch.testing.assert_close(swapped[v], views[v, perm], atol=1e-3, rtol=0)


# ----------------------------------------------------------------------------- in the data module


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("aug")
    splits = {"train": ["scene-0001", "scene-0002"], "val": ["scene-0002"]}
    build_fixture(r, [straight_scene("scene-0001", 6), straight_scene("scene-0002", 4)], version=VERSION,
                  splits=splits, image_wh=(80, 48))
    return r


def make_dm(root, **kw) -> NuScenesDataModule:
    args = dict(dataroot=str(root), version=VERSION, image_size=SIZE, batch_size=2, prepare_workers=0)
    args.update(kw)
    dm = NuScenesDataModule(**args)
    dm.prepare_data()
    return dm


def test_paper_config_options_reach_the_train_dataset_only(root):
    data = yaml.safe_load((REPO / "configs/pieces/data_paper.yaml").read_text())["data"]
    assert (data["augment"], data["photometric_distortion"], data["grid_mask_prob"]) == (True, True, 0.7)
    assert data["normalize_mean"] == [0.485, 0.456, 0.406] and data["normalize_std"] == [0.229, 0.224, 0.225]
    keys = ("augment", "photometric_distortion", "grid_mask_prob", "normalize_mean", "normalize_std")
    dm = make_dm(root, **{k: data[k] for k in keys})
    train = dm.train_dataset()
    assert train.photometric == PhotometricDistortion() and train.grid_mask == GridMask(0.7)
    assert dm.val_dataset().photometric is None and dm.val_dataset().grid_mask is None
    assert dm.test_dataset().photometric is None and dm.test_dataset().grid_mask is None
    demo = yaml.safe_load((REPO / "configs/pieces/demo_size.yaml").read_text())["data"]
    assert demo["augment"] is False
    plain = make_dm(root, augment=demo["augment"]).train_dataset()
    assert plain.photometric is None and plain.grid_mask is None
    only_mask = make_dm(root, augment=True, photometric_distortion=False, grid_mask_prob=0.3).train_dataset()
    assert only_mask.photometric is None and only_mask.grid_mask == GridMask(0.3)


def test_augmented_train_samples_are_deterministic_and_val_is_unchanged(root):
    dm, clean = make_dm(root, augment=True), make_dm(root)
    torch.manual_seed(0)
    a = dm.train_dataset()[3]
    torch.manual_seed(0)
    b = dm.train_dataset()[3]
    for key in ("img", "img_prev"):
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)
    assert (a["img"] - clean.train_dataset()[3]["img"]).abs().max() > 1e-2
    for k in range(len(clean.val_dataset())):
        torch.testing.assert_close(dm.val_dataset()[k]["img"], clean.val_dataset()[k]["img"], atol=0, rtol=0)


def test_grid_mask_is_shared_by_the_views_and_past_frames_of_one_input(root):
    dm = make_dm(root, augment=True, photometric_distortion=False, grid_mask_prob=1.0, num_past_frames=1)
    torch.manual_seed(3)
    s = dm.train_dataset()[4]  # scene-0001 keyframe 4: T-3 = keyframe 1, T-1 = keyframe 3
    zero = s["img"] == 0  # flat camera colours: zeros are masked pixels only
    assert zero.any() and not zero.all()
    assert (zero == zero[:1, :1]).all()  # the same mask in every view and channel
    assert torch.equal(s["img_past"][0] == 0, zero)
    prev_zero = s["img_prev"] == 0
    assert (prev_zero == prev_zero[:1, :1]).all() and not torch.equal(prev_zero, zero)  # its own draw


def test_augmentation_leaves_the_image_cache_on_disk_unchanged(root):
    clean = make_dm(root)
    for k in range(len(clean.train_dataset())):
        clean.train_dataset()[k]  # fills the cache file
    path = ImageStore.file_for(clean.train_dataset().cache.path, SIZE)
    before = path.read_bytes()
    dm = make_dm(root, augment=True, grid_mask_prob=1.0)
    torch.manual_seed(0)
    for k in range(len(dm.train_dataset())):
        dm.train_dataset()[k]
    assert path.read_bytes() == before


def _train_epoch(root, seed: int, workers: int = 2, epoch: int | None = None) -> tuple[list[str], list[torch.Tensor]]:
    """One epoch of the train loader the DataModule builds (grid mask on every input, no
    photometric distortion): the tokens in loader order and each batch's ``img``. ``epoch``:
    announced to the loader's sampler as Lightning does at an epoch start (``set_epoch``)."""
    dm = make_dm(root, augment=True, photometric_distortion=False, grid_mask_prob=1.0, num_workers=workers, seed=seed)
    dm.setup("fit")
    loader = dm.train_dataloader()
    if epoch is not None:
        loader.sampler.set_epoch(epoch)
    tokens, imgs = [], []
    for batch in loader:
        tokens += list(batch["token"])
        imgs.append(batch["img"])
    return tokens, imgs


def _by_token(tokens: list[str], imgs: list[torch.Tensor]) -> dict[str, torch.Tensor]:
    return dict(zip(tokens, (x for img in imgs for x in img)))


def _differ(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> int:
    """How many samples of ``a`` look different in ``b`` (the same tokens)."""
    assert sorted(a) == sorted(b)
    return sum(not torch.equal(a[t], b[t]) for t in a)


def test_worker_augmentation_follows_the_loader_seed(root):
    """With 2 loader workers: one seed twice gives the same batches bit for bit; two seeds give
    every sample other augmentations, compared both by sample and by position in the epoch (so
    a seed that changed only the order would fail); the workers draw their own masks; a sample's
    augmentation is the same with 0 workers (it is a function of the seed, the epoch and the sample,
    not of the worker that loads it) and changes with the epoch. Masks are where the flat camera
    colours are 0."""
    tokens, imgs = _train_epoch(root, 5)
    again_tokens, again = _train_epoch(root, 5)
    assert again_tokens == tokens and len(imgs) >= 3
    for a, b in zip(imgs, again):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    masks = [(img == 0).flatten(1) for img in imgs]  # [B, V*3*H*W] per batch
    assert all(m.any(1).all() and not m.all(1).any() for m in masks)  # every input has a grid mask
    other_tokens, other = _train_epoch(root, 6)
    other_masks = [(img == 0).flatten(1) for img in other]
    by_position = [not torch.equal(m[j], o[j]) for m, o in zip(masks, other_masks) for j in range(m.shape[0])]
    assert sum(by_position) >= len(by_position) - 1, by_position  # one equal by chance at most
    mine = _by_token(tokens, imgs)
    assert _differ(mine, _by_token(other_tokens, other)) >= len(tokens) - 1
    assert not torch.equal(masks[0], masks[1][: masks[0].shape[0]])  # batches 0 and 1: the two workers
    assert _differ(mine, _by_token(*_train_epoch(root, 5, workers=0))) == 0
    assert _differ(mine, _by_token(*_train_epoch(root, 5, epoch=1))) >= len(tokens) - 1
