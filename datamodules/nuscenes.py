"""The nuScenes LightningDataModule: cache -> datasets -> batches per :mod:`.schema`.

Images: each view is resized directly to ``image_size = (W, H)`` (default
(640, 384), LAW's input tensor size for 1600 x 900 cameras; the aspect change
is harmless because ``lidar2img`` is rescaled per axis: rows 0 and 1 are
multiplied by ``W / w`` and ``H / h`` of that camera's original size), then
normalised with ``normalize_mean/std`` (ImageNet, 0-1 scale). ``crop_top`` then drops
that many rows from the top of every resized view (the sky of a forward-looking camera:
no backbone cost for rows with nothing to plan from); ``lidar2img`` follows, its row 1
less ``crop_top`` times row 2, so every pixel keeps its ray. The batch's views are
``[H - crop_top, W]``.

Image cache (``image_cache=True``): resized uint8 views live in one file
``<cache>/images-chw-<W>x<H>.u8`` (a sparse numpy memmap created atomically by
``prepare_data``): a flag byte per sample, then ``[N, V, 3, H, W]`` RGB pixels.  A
sample is decoded once, its pixels written, then its flag set, so a reader
never takes a half-written sample; every process (DataLoader workers, DDP
ranks) shares the file.  Pixels are stored channel-first, ready for torch.  Skipped with a warning above ``image_cache_max_gb``.

Augmentation (``augment=True``, train split only; :mod:`.augment`): the release's
photometric distortion (``photometric_distortion``) on the 0-255 views, then
normalisation, then GridMask (``grid_mask_prob``) on the normalised views: one mask
per backbone input (frame T with its past frames, and frame T-3 with its own), shared
by the 6 views. The train loader's keys are ``(index, sample_seed)``
(:class:`.sampling.EpochShuffle`), and a sample's draws come from a generator seeded by
its ``sample_seed``, a function of (seed, epoch, sample): the same whichever worker loads
it, also after a resume. A plain integer key draws from torch's global RNG. The cached
pixels are copied first, never changed.

Temporal variant: ``img_past [P, V, 3, H, W]`` holds T-1..T-P and
``img_prev_past`` the P frames before T-3, walking ``prev_idx``; at a scene start
the earliest available frame repeats.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import tempfile
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset
from torchdata.stateful_dataloader import StatefulDataLoader

from .augment import GridMask, PhotometricDistortion
from .cache import Cache, DataError, load_cache
from .prepare import cache_path, expected_settings, prepare, validate_dataroot
from .sampling import EpochShuffle
from .schema import (AGENT_HUMAN, AGENT_VEHICLE, BEV_SIZE, CAMERAS, EVAL_RANGE_X, EVAL_RANGE_Y, N_FUTURE,
                     N_HISTORY, agent_group)

log = logging.getLogger(__name__)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
V = len(CAMERAS)
_FLAG_BYTES_ALIGN = 4096

# ----------------------------------------------------------------------------- splits


def available_splits(dataroot: str | Path, version: str) -> dict[str, list[str]]:
    """Official splits (``create_splits_scenes``) updated by ``<dataroot>/<version>/splits.json``,
    and ``all``: the scenes of ``train`` and ``val`` together (for a city filter, e.g. cross-city)."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = {k: list(v) for k, v in create_splits_scenes().items()}
    f = Path(dataroot) / version / "splits.json"
    if f.exists():
        try:
            custom = json.loads(f.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{f}: invalid JSON ({e.msg} at line {e.lineno})") from None
        if not isinstance(custom, dict) or not all(isinstance(v, list) for v in custom.values()):
            raise DataError(f"{f}: must be an object {{split: [scene names]}}")
        splits.update(custom)
    splits.setdefault("all", sorted({*splits.get("train", []), *splits.get("val", [])}))
    return splits


def read_token_file(path: str | Path) -> list[str]:
    """Sample tokens, one per line (blank lines and '#' comments ignored)."""
    p = Path(path)
    if not p.exists():
        raise DataError(f"token file {p} not found")
    toks = [ln.strip() for ln in p.read_text().splitlines()]
    toks = [t for t in toks if t and not t.startswith("#")]
    if not toks:
        raise DataError(f"token file {p} lists no tokens")
    return toks


def location_matches(location: str, cities: list[str] | None) -> bool:
    """True if ``cities`` is None or one entry equals or prefixes ``location`` ("singapore")."""
    return cities is None or any(location == c or location.startswith(c) for c in cities)


def select_indices(cache: Cache, splits: dict[str, list[str]], split: str, cities: list[str] | None = None,
                   token_file: str | None = None, option: str = "split") -> np.ndarray:
    """Cache indices of a split's samples, filtered by cities and a token file, in cache order.

    Raises:
        DataError: unknown split (lists the known ones), empty selection, or
            a token-file token outside the selection.
    """
    if split not in splits:
        raise DataError(f"{option} {split!r} unknown; available: {', '.join(sorted(splits))}")
    wanted = set(splits[split])
    scenes, locs = cache.meta["scenes"], cache.meta["scene_locations"]
    keep_scene = np.array([s in wanted and location_matches(loc, cities) for s, loc in zip(scenes, locs)], bool)
    idx = np.flatnonzero(keep_scene[cache.arrays["scene_idx"]]) if len(scenes) else np.zeros(0, np.int64)
    if len(idx) == 0:
        where = f" with cities {cities}" if cities is not None else ""
        raise DataError(f"{option} {split!r}{where} selects no samples of {cache.path}; its scenes: "
                        f"{', '.join(sorted(set(scenes)))[:300]}; locations: {sorted(set(locs))}")
    if token_file is not None:
        toks = read_token_file(token_file)
        pos = {cache.meta["tokens"][i]: i for i in idx}
        missing = [t for t in toks if t not in pos]
        if missing:
            raise DataError(f"token file {token_file}: token {missing[0]} is not a sample of {option} {split!r} "
                            f"({len(missing)} of {len(toks)} missing)")
        idx = np.sort(np.asarray([pos[t] for t in dict.fromkeys(toks)], np.int64))
    return idx


def split_holdout(cache: Cache, idx: np.ndarray, n_scenes: int,
                  option: str = "--data.holdout_scenes") -> tuple[np.ndarray, np.ndarray]:
    """(kept, held out) cache indices: ``n_scenes`` of the ``S`` scenes of ``idx`` (in order
    of appearance) are held out, evenly spaced: scene positions ``(2j + 1) S // (2 n)``.

    Raises:
        DataError: ``n_scenes`` leaves no scene to train on.
    """
    scene_of = cache.arrays["scene_idx"][idx]
    scenes = list(dict.fromkeys(scene_of.tolist()))
    if n_scenes >= len(scenes):
        raise DataError(f"{option}={n_scenes} must be smaller than the train split's "
                        f"{len(scenes)} scenes")
    held = {scenes[(2 * j + 1) * len(scenes) // (2 * n_scenes)] for j in range(n_scenes)}
    out = np.isin(scene_of, sorted(held))
    return idx[~out], idx[out]


# ----------------------------------------------------------------------------- images


def resize_rgb(bgr: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """RGB uint8 ``[H, W, 3]`` of a BGR image resized to ``size_wh`` (INTER_AREA when shrinking)."""
    import cv2

    w, h = size_wh
    if bgr.shape[1] != w or bgr.shape[0] != h:
        interp = cv2.INTER_AREA if bgr.shape[1] > w else cv2.INTER_LINEAR
        bgr = cv2.resize(bgr, (w, h), interpolation=interp)
    return np.ascontiguousarray(bgr[:, :, ::-1])


def read_image(path: str | Path, size_wh: tuple[int, int]) -> np.ndarray:
    """RGB uint8 ``[H, W, 3]`` of an image file resized to ``size_wh`` (:func:`resize_rgb`)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"image file {path} not found or not readable")
    return resize_rgb(img, size_wh)


def normalisation(mean, std) -> tuple[torch.Tensor, torch.Tensor]:
    """``(scale, shift)`` ``[1, 3, 1, 1]`` float32 with ``x * scale - shift = (x / 255 - mean) / std``."""
    mean = torch.tensor(mean, dtype=torch.float64).view(1, 3, 1, 1)
    std = torch.tensor(std, dtype=torch.float64).view(1, 3, 1, 1)
    return (1.0 / (255.0 * std)).float(), (mean / std).float()


def view_lidar2img(lidar2img: np.ndarray, img_size: np.ndarray, image_size: tuple[int, int],
                   crop_top: int = 0) -> np.ndarray:
    """``lidar2img [..., V, 4, 4]`` of camera files of ``img_size [..., V, 2]`` (w, h) -> that of
    the views resized to ``image_size`` (W, H), ``crop_top`` rows dropped: rows 0 and 1 times
    ``W / w`` and ``H / h``, then row 1 less ``crop_top`` times row 2. float32."""
    w, h = image_size
    scale = np.ones((*img_size.shape[:-1], 4), np.float64)
    scale[..., 0] = w / img_size[..., 0]
    scale[..., 1] = h / img_size[..., 1]
    l2i = scale[..., None] * lidar2img
    l2i[..., 1, :] -= crop_top * l2i[..., 2, :]  # v' = v - crop_top
    return l2i.astype(np.float32)


class ImageStore:
    """Resized uint8 views of every cache sample in one shared memmap file (see module docstring)."""

    def __init__(self, path: Path, n: int, size_wh: tuple[int, int]):
        self.path, self.n, self.size_wh = Path(path), n, tuple(size_wh)
        self.offset = -(-n // _FLAG_BYTES_ALIGN) * _FLAG_BYTES_ALIGN
        self._pid = None
        self._flags = self._pix = None

    @property
    def nbytes(self) -> int:
        w, h = self.size_wh
        return self.offset + self.n * V * h * w * 3

    @staticmethod
    def file_for(cache_dir: Path, size_wh: tuple[int, int]) -> Path:
        return Path(cache_dir) / f"images-chw-{size_wh[0]}x{size_wh[1]}.u8"

    def create(self) -> None:
        """Create the (sparse) file atomically if it is not there."""
        if self.path.exists() and self.path.stat().st_size == self.nbytes:
            return
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=self.path.parent)
        try:
            os.ftruncate(fd, self.nbytes)
            os.close(fd)
            os.replace(tmp, self.path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    def _open(self) -> None:
        if self._pid != os.getpid():
            w, h = self.size_wh
            self._flags = np.memmap(self.path, np.uint8, "r+", 0, (self.n,))
            self._pix = np.memmap(self.path, np.uint8, "r+", self.offset, (self.n, V, 3, h, w))
            self._pid = os.getpid()

    def get(self, i: int, load) -> np.ndarray:
        """RGB views ``[V, 3, H, W]`` uint8 of sample ``i``; ``load()`` decodes them on a miss."""
        self._open()
        if self._flags[i]:
            return np.array(self._pix[i])
        views = load()
        self._pix[i] = views
        self._flags[i] = 1
        return views

    def __getstate__(self):
        return {"path": self.path, "n": self.n, "size_wh": self.size_wh}

    def __setstate__(self, state):
        self.__init__(state["path"], state["n"], state["size_wh"])


# ----------------------------------------------------------------------------- dataset


class NuScenesDataset(Dataset):
    """Samples of one split as schema dicts without the batch dimension (see :func:`collate`)."""

    def __init__(self, cache: Cache, indices: np.ndarray, dataroot: str | Path,
                 image_size: tuple[int, int] = (640, 384), mean=IMAGENET_MEAN, std=IMAGENET_STD,
                 photometric: PhotometricDistortion | None = None, grid_mask: GridMask | None = None,
                 num_past_frames: int = 0, max_agents: int | None = None, image_store: ImageStore | None = None,
                 crop_top: int = 0):
        self.cache, self.indices, self.dataroot = cache, np.asarray(indices, np.int64), Path(dataroot)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        if not 0 <= int(crop_top) < self.image_size[1]:
            raise DataError(f"--data.crop_top must be in [0, {self.image_size[1]}) for image_size "
                            f"{list(self.image_size)}, got {crop_top}")
        self.crop_top = int(crop_top)
        self.scale, self.shift = normalisation(mean, std)
        self.num_past_frames, self.max_agents, self.store = int(num_past_frames), max_agents, image_store
        self.photometric, self.grid_mask = photometric, grid_mask
        self.agent_group = np.array([agent_group(c) for c in cache.meta["categories"]] or [0], np.int64)
        a = cache.arrays
        self.lidar2img = view_lidar2img(a["lidar2img"], a["img_size"], self.image_size, self.crop_top)  # [N, V, 4, 4]

    def __len__(self) -> int:
        return len(self.indices)

    def _views_u8(self, i: int) -> np.ndarray:
        def load():
            views = [read_image(self.dataroot / p, self.image_size) for p in self.cache.meta["cam_paths"][i]]
            return np.ascontiguousarray(np.stack(views).transpose(0, 3, 1, 2))

        return self.store.get(i, load) if self.store is not None else load()

    def images(self, i: int, switches: torch.Tensor | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """``[V, 3, H, W]`` float32 normalised views of cache sample ``i``; with ``switches``
        (``[7]`` bool of :meth:`PhotometricDistortion.draw_switches`) photometrically distorted,
        its values drawn from ``generator``."""
        x = torch.from_numpy(self._views_u8(i)[:, :, self.crop_top:]).float()  # a copy: the cached pixels stay untouched
        if self.photometric is not None and switches is not None:
            x = self.photometric(x, switches, generator)
        return x.mul_(self.scale).sub_(self.shift)  # (x / 255 - mean) / std, contiguous and in place

    def _apply_grid_mask(self, out: dict, generator: torch.Generator | None = None) -> None:
        """GridMask on ``out`` in place of its image tensors: one draw for frame T with its
        past frames (``img``, ``img_past``: one early-fused backbone input), one for T-3."""
        if self.grid_mask is None:
            return
        h, w = out["img"].shape[-2:]
        for keys in (("img", "img_past"), ("img_prev", "img_prev_past")):
            mask = self.grid_mask.draw(h, w, generator)
            if mask is not None:
                for key in keys:
                    if key in out:
                        out[key] = out[key] * mask  # new tensors: frames shared by both inputs stay clean

    def past_indices(self, i: int) -> list[int]:
        """Cache indices of the P keyframes before cache sample ``i``, newest first
        (the earliest available repeats at a scene start)."""
        prev, out, j = self.cache.arrays["prev_idx"], [], i
        for _ in range(self.num_past_frames):
            j = int(prev[j]) if prev[j] >= 0 else j
            out.append(j)
        return out

    def agents(self, i: int) -> dict[str, torch.Tensor]:
        c = self.cache
        boxes = c.rows("agent_boxes", i)
        order = np.arange(len(boxes))
        if self.max_agents is not None and len(boxes) > self.max_agents:
            order = np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]), kind="stable")[: self.max_agents]
        boxes = boxes[order]
        cls = self.agent_group[c.rows("agent_category", i)[order]] if len(order) else np.zeros(0, np.int64)
        pts = c.rows("agent_num_pts", i)[order]
        evalm = (np.isin(cls, (AGENT_VEHICLE, AGENT_HUMAN)) & (pts > 0) & (np.abs(boxes[:, 0]) <= EVAL_RANGE_X)
                 & (np.abs(boxes[:, 1]) <= EVAL_RANGE_Y))
        return {
            "agent_boxes": torch.from_numpy(np.ascontiguousarray(boxes, np.float32)),
            "agent_fut_boxes": torch.from_numpy(np.ascontiguousarray(c.rows("agent_fut_boxes", i)[order])),
            "agent_fut_masks": torch.from_numpy(np.ascontiguousarray(c.rows("agent_fut_masks", i)[order])),
            "agent_cls": torch.from_numpy(cls.astype(np.int64)),
            "agent_num_pts": torch.from_numpy(pts.astype(np.int64)),
            "agent_eval_mask": torch.from_numpy(evalm),
        }

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        """Sample ``key``: an index, or ``(index, sample_seed)`` from :class:`.sampling.EpochShuffle`
        (the augmentation's draws then come from a generator seeded by ``sample_seed``)."""
        k, sample_seed = key if isinstance(key, tuple) else (key, None)
        gen = torch.Generator().manual_seed(sample_seed) if sample_seed is not None else None
        i = int(self.indices[k])
        a, meta = self.cache.arrays, self.cache.meta
        j = int(a["prev3_idx"][i])
        # A keyframe needed twice (T-3 := T at a scene start, the earliest past frame
        # repeated) is read and normalised once. The photometric switches are drawn once
        # per sample, shared by all its frames (the release's aug_random_int).
        frames: dict[int, torch.Tensor] = {}
        switches = self.photometric.draw_switches(gen) if self.photometric is not None else None

        def views(idx: int) -> torch.Tensor:
            if idx not in frames:
                frames[idx] = self.images(idx, switches, gen)
            return frames[idx]

        out = {
            "img": views(i),
            "img_prev": views(j),
            "lidar2img": torch.from_numpy(self.lidar2img[i]),
            "lidar2img_prev": torch.from_numpy(self.lidar2img[j]),
            "has_prev": torch.tensor(bool(a["has_prev"][i])),
            "ego_fut_trajs": torch.from_numpy(a["ego_fut_trajs"][i]),
            "ego_fut_masks": torch.from_numpy(a["ego_fut_masks"][i]),
            "fut_valid_flag": torch.tensor(bool(a["fut_valid"][i])),
            "ego_fut_cmd": torch.nn.functional.one_hot(torch.tensor(int(a["cmd"][i])), 3).float(),
            "ego_his_trajs": torch.from_numpy(a["ego_his_trajs"][i]),
            "ego_his_trajs_prev": torch.from_numpy(a["ego_his_trajs"][j]),
            "ego_fut_trajs_prev": torch.from_numpy(a["ego_fut_trajs"][j]),
            "ego_fut_masks_prev": torch.from_numpy(a["ego_fut_masks"][j]),
            "ego_fut_cmd_prev": torch.nn.functional.one_hot(torch.tensor(int(a["cmd"][j])), 3).float(),
            "drivable_bev": torch.from_numpy(self.cache.drivable_bev(i)),
            "token": meta["tokens"][i],
            "scene": meta["scenes"][int(a["scene_idx"][i])],
            "location": meta["scene_locations"][int(a["scene_idx"][i])],
        }
        if self.num_past_frames > 0:
            out["img_past"] = torch.stack([views(p) for p in self.past_indices(i)])
            out["img_prev_past"] = torch.stack([views(p) for p in self.past_indices(j)])
        self._apply_grid_mask(out, gen)
        out.update(self.agents(i))
        # frame T-3 as perfect perception sees it (model.perception privileged): its agents and map
        prev = self.agents(j)
        out.update({f"{k}_prev": prev[k] for k in PREV_AGENT_KEYS})
        out["drivable_bev_prev"] = torch.from_numpy(self.cache.drivable_bev(j))
        return out


AGENT_KEYS = ("agent_boxes", "agent_fut_boxes", "agent_fut_masks", "agent_cls", "agent_num_pts", "agent_eval_mask")
PREV_AGENT_KEYS = ("agent_boxes", "agent_fut_boxes", "agent_fut_masks", "agent_cls")  # also at T-3, suffix _prev
STRING_KEYS = ("token", "scene", "location")
_AGENT_TAILS = {"agent_boxes": (5,), "agent_fut_boxes": (N_FUTURE, 5), "agent_fut_masks": (N_FUTURE,),
                "agent_cls": (), "agent_num_pts": (), "agent_eval_mask": ()}


def _pad_agents(samples: list[dict], keys: tuple[str, ...], suffix: str) -> dict:
    """The agent keys ``k + suffix`` of ``samples`` padded to ``A = max(1, most agents)``, and
    ``agent_valid + suffix`` (False for padding)."""
    count = [len(s["agent_boxes" + suffix]) for s in samples]
    b, a = len(samples), max(1, max(count))
    batch = {}
    for key in keys:
        k = key + suffix
        out = torch.zeros((b, a) + _AGENT_TAILS[key], dtype=samples[0][k].dtype)
        for n, s in enumerate(samples):
            out[n, : len(s[k])] = s[k]
        batch[k] = out
    valid = torch.zeros(b, a, dtype=torch.bool)
    for n, c in enumerate(count):
        valid[n, :c] = True
    batch["agent_valid" + suffix] = valid
    return batch


def collate(samples: list[dict]) -> dict:
    """Stack samples into a schema batch; agents padded to ``A = max(1, most agents)`` with ``agent_valid``
    (those of frame T-3, where the samples have them, likewise with ``agent_valid_prev``)."""
    padded = set(AGENT_KEYS) | {k + "_prev" for k in PREV_AGENT_KEYS}
    batch = {}
    for key in samples[0]:
        if key in STRING_KEYS:
            batch[key] = [s[key] for s in samples]
        elif key not in padded:
            batch[key] = torch.stack([s[key] for s in samples])
    batch.update(_pad_agents(samples, AGENT_KEYS, ""))
    if "agent_boxes_prev" in samples[0]:
        batch.update(_pad_agents(samples, PREV_AGENT_KEYS, "_prev"))
    return batch


def check_batch(batch: dict, num_past_frames: int | None = None) -> None:
    """Raise ValueError naming the first key whose presence, shape or dtype breaks :mod:`.schema`."""
    if "img" not in batch:
        raise ValueError("batch: missing key 'img'")
    b, v, _, h, w = batch["img"].shape
    a = batch["agent_boxes"].shape[1] if "agent_boxes" in batch else 1
    a_prev = batch["agent_boxes_prev"].shape[1] if "agent_boxes_prev" in batch else 1
    n = N_FUTURE
    spec = {
        "img": ((b, V, 3, h, w), torch.float32), "img_prev": ((b, V, 3, h, w), torch.float32),
        "lidar2img": ((b, V, 4, 4), torch.float32), "lidar2img_prev": ((b, V, 4, 4), torch.float32),
        "has_prev": ((b,), torch.bool), "ego_fut_trajs": ((b, n, 2), torch.float32),
        "ego_fut_masks": ((b, n), torch.float32), "fut_valid_flag": ((b,), torch.bool),
        "ego_fut_cmd": ((b, 3), torch.float32), "ego_his_trajs": ((b, N_HISTORY, 2), torch.float32),
        "ego_fut_trajs_prev": ((b, n, 2), torch.float32), "ego_fut_cmd_prev": ((b, 3), torch.float32),
        "ego_fut_masks_prev": ((b, n), torch.float32), "ego_his_trajs_prev": ((b, N_HISTORY, 2), torch.float32),
        "agent_boxes": ((b, a, 5), torch.float32), "agent_fut_boxes": ((b, a, n, 5), torch.float32),
        "agent_fut_masks": ((b, a, n), torch.float32), "agent_valid": ((b, a), torch.bool),
        "agent_cls": ((b, a), torch.int64), "agent_num_pts": ((b, a), torch.int64),
        "agent_eval_mask": ((b, a), torch.bool), "drivable_bev": ((b, BEV_SIZE, BEV_SIZE), torch.bool),
        "agent_boxes_prev": ((b, a_prev, 5), torch.float32), "agent_fut_boxes_prev": ((b, a_prev, n, 5), torch.float32),
        "agent_fut_masks_prev": ((b, a_prev, n), torch.float32), "agent_valid_prev": ((b, a_prev), torch.bool),
        "agent_cls_prev": ((b, a_prev), torch.int64), "drivable_bev_prev": ((b, BEV_SIZE, BEV_SIZE), torch.bool),
    }
    p = num_past_frames if num_past_frames is not None else (batch["img_past"].shape[1] if "img_past" in batch
                                                              else 0)
    if p > 0:
        spec["img_past"] = ((b, p, V, 3, h, w), torch.float32)
        spec["img_prev_past"] = ((b, p, V, 3, h, w), torch.float32)
    if v != V:
        raise ValueError(f"batch['img']: {v} views, expected {V}")
    expected = set(spec) | set(STRING_KEYS)
    extra = set(batch) - expected
    if extra:
        raise ValueError(f"batch: unexpected keys {sorted(extra)}")
    for key, (shape, dtype) in spec.items():
        if key not in batch:
            raise ValueError(f"batch: missing key {key!r}")
        t = batch[key]
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or t.dtype != dtype:
            got = (tuple(t.shape), t.dtype) if isinstance(t, torch.Tensor) else type(t).__name__
            raise ValueError(f"batch[{key!r}]: got {got}, expected {shape} {dtype}")
    if a < 1:
        raise ValueError("batch['agent_boxes']: needs at least 1 agent slot")
    for key in STRING_KEYS:
        if key not in batch:
            raise ValueError(f"batch: missing key {key!r}")
        if not isinstance(batch[key], list) or len(batch[key]) != b or not all(isinstance(s, str) for s in batch[key]):
            raise ValueError(f"batch[{key!r}]: expected a list of {b} str")


# ----------------------------------------------------------------------------- datamodule


class NuScenesDataModule(L.LightningDataModule):
    """nuScenes-format data (real or synthetic) as schema batches.

    Args:
        dataroot: nuScenes dataroot (``<dataroot>/<version>/*.json``).
        version: table folder (``v1.0-mini``, ``v1.0-trainval``, ``v1.0-synth``).
        cache_dir: parent of the prepared caches; default ``<dataroot>/cache``.
        train_split, val_split, test_split: split names: official nuScenes
            ones (``create_splits_scenes``) or keys of ``<version>/splits.json``.
        predict_split: split of ``predict_dataloader`` (default: test_split, no token file).
        train_cities, val_cities, test_cities: keep scenes whose location
            equals or starts with an entry (``["singapore"]``, ``["boston-seaport"]``).
        token_file, val_token_file: restrict test / val to the listed sample tokens.
        image_size: ``(W, H)`` of the resized views.
        crop_top: rows dropped from the top of each resized view (the sky), ``lidar2img``
            adjusted; the batch's views are ``H - crop_top`` high. 0 (default): none.
        normalize_mean, normalize_std: per-channel, 0-1 scale.
        augment: train-time augmentation of the train split (never val / test / holdout):
            the two below. False (default): none, whatever they say.
        photometric_distortion: with ``augment``, the release's photometric distortion
            (:class:`~coirl.datamodules.augment.PhotometricDistortion`).
        grid_mask_prob: with ``augment``, the probability of the release's GridMask per
            backbone input (:class:`~coirl.datamodules.augment.GridMask`; release: 0.7);
            0 turns it off.
        num_past_frames: ``P`` of the temporal variant (adds ``img_past``).
        batch_size, num_workers: DataLoader settings (val/test use the same).
        synthesize, synth_preset, synth_seed: build the synthetic world when
            ``<dataroot>/<version>`` is missing.
        image_cache, image_cache_max_gb: the shared resized-image memmap.
        max_agents: keep the nearest ``max_agents`` agents per sample.
        holdout_scenes: hold this many scenes of the train split out of training
            (evenly spaced in split order, see :func:`split_holdout`): they form the
            ``holdout`` set that ``Competition(score_on="holdout")`` scores the actors
            on. 0 (default, the paper): every train scene is trained on.
        train_slice_scenes: evaluate this many train scenes (evenly spaced among the trained
            ones) beside validation, as a second validation loader (``train_slice/...``
            metrics): a diagnostic of over- and under-fitting. 0 (default): none.
        seed: the training order and augmentation seed (:class:`.sampling.EpochShuffle`);
            None (default): the run's seed (``seed_everything``, Lightning's ``PL_GLOBAL_SEED``;
            0 without one), so seeds of a plan differ in data order too.
        prepare_workers: processes of the cache build (None: automatic).
    """

    def __init__(self, dataroot: str = "data/synth-demo", version: str = "v1.0-synth",
                 cache_dir: str | None = None, train_split: str = "train", val_split: str = "val",
                 test_split: str = "val", predict_split: str | None = None,
                 train_cities: list[str] | None = None, val_cities: list[str] | None = None,
                 test_cities: list[str] | None = None, token_file: str | None = None,
                 val_token_file: str | None = None, image_size: tuple[int, int] = (640, 384),
                 normalize_mean: tuple[float, float, float] = IMAGENET_MEAN,
                 normalize_std: tuple[float, float, float] = IMAGENET_STD, augment: bool = False,
                 photometric_distortion: bool = True, grid_mask_prob: float = 0.7,
                 num_past_frames: int = 0, batch_size: int = 1, num_workers: int = 0,
                 synthesize: bool = False, synth_preset: str = "demo", synth_seed: int = 0,
                 image_cache: bool = True, image_cache_max_gb: float = 16.0, max_agents: int | None = None,
                 holdout_scenes: int = 0, train_slice_scenes: int = 0, seed: int | None = None, prepare_workers: int | None = None,
                 crop_top: int = 0):
        super().__init__()
        self.save_hyperparameters()
        if len(image_size) != 2 or min(image_size) < 1:
            raise DataError(f"--data.image_size must be (W, H) positive, got {image_size}")
        if not 0 <= crop_top < image_size[1]:
            raise DataError(f"--data.crop_top must be in [0, {image_size[1]}) for --data.image_size "
                            f"{list(image_size)}, got {crop_top}")
        if num_past_frames < 0:
            raise DataError(f"--data.num_past_frames must be >= 0, got {num_past_frames}")
        if max_agents is not None and max_agents < 1:
            raise DataError(f"--data.max_agents must be >= 1 or null, got {max_agents}")
        if train_slice_scenes < 0:
            raise DataError(f"--data.train_slice_scenes must be >= 0, got {train_slice_scenes}")
        if holdout_scenes < 0:
            raise DataError(f"--data.holdout_scenes must be >= 0, got {holdout_scenes}")
        if not 0.0 <= grid_mask_prob <= 1.0:
            raise DataError(f"--data.grid_mask_prob must be in [0, 1], got {grid_mask_prob}")
        self.dataroot, self.version = Path(dataroot), version
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self.dataroot / "cache"
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.cache: Cache | None = None
        self._splits: dict[str, list[str]] | None = None
        self._datasets: dict[str, NuScenesDataset] = {}

    # -- preparation
    def prepare_data(self) -> None:
        """Synthesize if asked and needed, build the cache and the image-cache file (rank 0)."""
        hp = self.hparams
        if hp.synthesize:
            from .synth import WORLD_VERSION, synthesize, world_version_of

            have = world_version_of(self.dataroot)
            stale = (self.dataroot / self.version).is_dir() and have is not None and have != WORLD_VERSION
            if stale:
                print(f"coirl: {self.dataroot} holds a synthetic world of version {have}; the generator is at "
                      f"version {WORLD_VERSION}: re-synthesising it", file=sys.stderr, flush=True)
            if stale or not (self.dataroot / self.version).is_dir():
                synthesize(str(self.dataroot), preset=hp.synth_preset, seed=hp.synth_seed, version=self.version,
                           overwrite=stale)
        path = prepare(self.dataroot, self.version, self.cache_dir, num_workers=hp.prepare_workers)
        store = self._image_store(path)
        if store is not None:
            store.create()

    def _image_store(self, path: Path) -> ImageStore | None:
        if not self.hparams.image_cache:
            return None
        with open(path / "meta.json") as fh:
            n = len(json.load(fh)["tokens"])
        store = ImageStore(ImageStore.file_for(path, self.image_size), n, self.image_size)
        if store.nbytes > self.hparams.image_cache_max_gb * 2**30:
            log.warning("image cache of %.1f GB exceeds image_cache_max_gb=%.1f: decoding images on the fly",
                        store.nbytes / 2**30, self.hparams.image_cache_max_gb)
            return None
        return store

    def _load(self) -> Cache:
        if self.cache is None:
            validate_dataroot(self.dataroot, self.version)
            path = cache_path(self.dataroot, self.version, self.cache_dir)
            if not (path / "settings.json").exists() or (
                    self.hparams.image_cache and self._image_store(path) is not None
                    and not ImageStore.file_for(path, self.image_size).exists()):
                self.prepare_data()
            self.cache = load_cache(path, expected_settings(self.dataroot, self.version))
            self._splits = available_splits(self.dataroot, self.version)
        return self.cache

    # -- datasets
    def indices(self, which: str) -> np.ndarray:
        """Cache indices of ``which`` in {train, holdout, val, test, predict}; ``train``
        excludes the ``holdout_scenes`` held-out scenes, ``holdout`` is them."""
        hp = self.hparams
        cache = self._load()
        if which == "holdout" and hp.holdout_scenes == 0:
            raise DataError("the holdout set is empty: set --data.holdout_scenes > 0 "
                            "(needed by Competition(score_on='holdout'))")
        if which == "train_slice":
            train = self.indices("train")
            if hp.train_slice_scenes == 0:
                raise DataError("the train slice is empty: set --data.train_slice_scenes > 0")
            return split_holdout(cache, train, hp.train_slice_scenes, option="--data.train_slice_scenes")[1]
        key = "train" if which == "holdout" else which
        split, cities, tokens = {
            "train": (hp.train_split, hp.train_cities, None),
            "val": (hp.val_split, hp.val_cities, hp.val_token_file),
            "test": (hp.test_split, hp.test_cities, hp.token_file),
            "predict": (hp.predict_split or hp.test_split, hp.test_cities, None),
        }[key]
        idx = select_indices(cache, self._splits, split, cities, tokens, option=f"--data.{key}_split")
        if key == "train" and hp.holdout_scenes > 0:
            train, held = split_holdout(cache, idx, hp.holdout_scenes)
            return held if which == "holdout" else train
        return idx

    def dataset(self, which: str) -> NuScenesDataset:
        """The dataset of ``which`` in {train, holdout, val, test, predict} (built on first use)."""
        if which not in self._datasets:
            hp = self.hparams
            cache = self._load()
            augment = hp.augment and which == "train"
            self._datasets[which] = NuScenesDataset(
                cache, self.indices(which), self.dataroot, self.image_size, hp.normalize_mean, hp.normalize_std,
                photometric=PhotometricDistortion() if augment and hp.photometric_distortion else None,
                grid_mask=GridMask(hp.grid_mask_prob) if augment and hp.grid_mask_prob > 0 else None,
                num_past_frames=hp.num_past_frames, max_agents=hp.max_agents,
                image_store=self._image_store(cache.path), crop_top=hp.crop_top)
        return self._datasets[which]

    def train_dataset(self) -> NuScenesDataset:
        return self.dataset("train")

    def val_dataset(self) -> NuScenesDataset:
        return self.dataset("val")

    def test_dataset(self) -> NuScenesDataset:
        return self.dataset("test")

    def setup(self, stage: str | None = None) -> None:
        """Load the cache and build the datasets of ``stage`` (fit / validate / test / predict / None)."""
        names = {"fit": ["train", "val"], "validate": ["val"], "test": ["test"], "predict": ["predict"],
                 None: ["train", "val", "test"]}[stage]
        for name in names:
            self.dataset(name)

    # -- loaders
    def _loader(self, which: str, shuffle: bool) -> DataLoader:
        """A ``StatefulDataLoader`` (torchdata): Lightning saves its position in checkpoints, so a
        run stopped mid-epoch resumes at the next batch. Shuffled, its order is a function of
        (``seed``, epoch) (:class:`.sampling.EpochShuffle`, this rank's share under DDP); the
        generator only seeds the workers' base seed, so no loader draws from the global RNG."""
        hp = self.hparams
        ds = self.dataset(which)
        seed = self.data_seed()
        sampler = None
        if shuffle:
            trainer = getattr(self, "trainer", None)
            ranks = (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)
            sampler = EpochShuffle(ds, num_replicas=ranks[0], rank=ranks[1], seed=seed)
        return StatefulDataLoader(ds, batch_size=hp.batch_size, sampler=sampler,
                                  generator=torch.Generator().manual_seed(seed),
                                  num_workers=hp.num_workers, collate_fn=collate,
                                  persistent_workers=hp.num_workers > 0, drop_last=False)

    def data_seed(self) -> int:
        """``--data.seed``, or the run's seed when it is None (``PL_GLOBAL_SEED``, else 0)."""
        seed = self.hparams.seed
        return int(seed) if seed is not None else int(os.environ.get("PL_GLOBAL_SEED", 0))

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader | list[DataLoader]:
        """The validation loader, and the train-slice loader second with ``train_slice_scenes``."""
        if self.hparams.train_slice_scenes > 0:
            return [self._loader("val", shuffle=False), self._loader("train_slice", shuffle=False)]
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("predict", shuffle=False)

    def holdout_dataloader(self, rank: int = 0, world_size: int = 1) -> DataLoader:
        """The held-out train scenes (``holdout_scenes``), rank ``rank``'s shard of
        ``world_size`` (samples ``rank::world_size``), in order, in the main process."""
        ds = self.dataset("holdout")
        return DataLoader(Subset(ds, range(rank, len(ds), world_size)), batch_size=self.hparams.batch_size,
                          shuffle=False, num_workers=0, collate_fn=collate)

    # -- statistics
    def mean_trajectory_per_command(self) -> torch.Tensor:
        """``[3, 6, 2]`` mean expert displacements per command (right, left, straight) over the
        train split's fut_valid samples; a command without samples gets the overall mean."""
        a = self._load().arrays
        idx = self.indices("train")
        idx = idx[a["fut_valid"][idx]]
        if len(idx) == 0:
            raise DataError(f"--data.train_split {self.hparams.train_split!r} has no fut_valid samples")
        trajs, cmds = a["ego_fut_trajs"][idx].astype(np.float64), a["cmd"][idx]
        overall = trajs.mean(0)
        out = np.stack([trajs[cmds == c].mean(0) if (cmds == c).any() else overall for c in range(3)])
        return torch.from_numpy(out.astype(np.float32))
