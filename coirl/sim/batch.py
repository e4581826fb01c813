"""The planner's inputs, built exactly as :class:`coirl.datamodules.nuscenes.NuScenesDataset` builds them.

Per view (``CAMERAS`` order): the camera image (as decoded from its JPEG, see :mod:`.render`)
resized to ``image_size = (W, H)`` with ``read_image``'s interpolation (INTER_AREA when
shrinking, else INTER_LINEAR), BGR -> RGB, channel first, ``crop_top`` rows dropped, then
``(x / 255 - mean) / std`` with the dataset's float32 ``scale`` / ``shift``. ``lidar2img`` is the
world's calibration's (:meth:`coirl.datamodules.synth.rig.Calibration.lidar2img`) through the
dataset's :func:`~coirl.datamodules.nuscenes.view_lidar2img` (rows 0 and 1 scaled by ``W / w`` and
``H / h`` of the camera file, row 1 less ``crop_top`` times row 2). The ego history and the
command come from :func:`coirl.datamodules.prepare.ego_offsets`, the rule that wrote the cache.

``tests/test_sim.py`` checks these against the DataModule's batch of the same keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from coirl.datamodules.nuscenes import IMAGENET_MEAN, IMAGENET_STD, normalisation, resize_rgb, view_lidar2img
from coirl.datamodules.prepare import ego_offsets
from coirl.datamodules.schema import CAMERAS
from coirl.datamodules.synth.rig import Calibration


@dataclass(frozen=True)
class ViewSpec:
    """What the DataModule does to each view: ``image_size (W, H)``, ``crop_top``, mean / std (0-1)."""

    image_size: tuple[int, int]
    crop_top: int = 0
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    num_past_frames: int = 0


def normalised_views(images: dict[str, np.ndarray], spec: ViewSpec) -> torch.Tensor:
    """``[V, 3, H - crop_top, W]`` float32 views from BGR images per channel."""
    u8 = np.ascontiguousarray(np.stack([resize_rgb(images[ch], spec.image_size) for ch in CAMERAS]).transpose(0, 3, 1, 2))
    scale, shift = normalisation(spec.mean, spec.std)
    return torch.from_numpy(u8[:, :, spec.crop_top:]).float().mul_(scale).sub_(shift)


def lidar2img(calib: Calibration, spec: ViewSpec) -> torch.Tensor:
    """``[V, 4, 4]`` float32 lidar -> pixel of the resized, cropped views."""
    size = np.asarray(calib.size, np.float64)
    return torch.from_numpy(view_lidar2img(calib.lidar2img(), size, spec.image_size, spec.crop_top))


def history_and_command(past: list[np.ndarray], target: np.ndarray) -> tuple[torch.Tensor, int]:
    """(``ego_his_trajs [2, 2]`` float32, command) from lidar-frame points of the current frame.

    Args:
        past: lidar origins of the previous keyframes in the current lidar frame, oldest first
            (fewer than 2 at a scene start: the earliest repeats, as in the cache).
        target: the lidar-frame point ``[2]`` 3 s ahead whose x decides the command
            (:mod:`coirl.sim.command`).
    """
    pos = np.stack([*past, np.zeros(2), np.asarray(target, float)])
    rec = ego_offsets(pos, len(past))
    return torch.from_numpy(rec["ego_his_trajs"]), int(rec["cmd"])


def planner_batch(img: torch.Tensor, past: list[torch.Tensor], l2i: torch.Tensor, ego_his: torch.Tensor,
                  cmd: int) -> dict[str, torch.Tensor]:
    """A batch of one with the DataModule's keys: img ``[1, V, 3, H, W]``, img_past
    ``[1, P, V, 3, H, W]`` (P = ``len(past)`` > 0 only), lidar2img ``[1, V, 4, 4]``,
    ego_fut_cmd ``[1, 3]`` one-hot, ego_his_trajs ``[1, 2, 2]``."""
    b = {"img": img[None], "lidar2img": l2i[None],
         "ego_fut_cmd": torch.nn.functional.one_hot(torch.tensor(cmd), 3).float()[None],
         "ego_his_trajs": ego_his[None]}
    if past:
        b["img_past"] = torch.stack(past)[None]
    return b
