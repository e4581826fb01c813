"""The planner's inputs, built exactly as :class:`coirl.datamodules.nuscenes.NuScenesDataset` builds them.

Per view (``CAMERAS`` order): the camera image (as decoded from its JPEG, see :mod:`.render`)
resized to ``image_size = (W, H)`` with ``read_image``'s interpolation (INTER_AREA when
shrinking, else INTER_LINEAR), BGR -> RGB, channel first, ``crop_top`` rows dropped, then
``(x / 255 - mean) / std`` with the dataset's float32 ``scale`` / ``shift``. ``lidar2img`` is the
world's calibration's (:meth:`coirl.datamodules.synth.rig.Calibration.lidar2img`) through the
dataset's :func:`~coirl.datamodules.nuscenes.view_lidar2img` (rows 0 and 1 scaled by ``W / w`` and
``H / h`` of the camera file, row 1 less ``crop_top`` times row 2). The ego history and the
command come from :func:`coirl.datamodules.prepare.ego_offsets`, the rule that wrote the cache.

For a privileged planner (``model.perception: privileged``) :func:`agent_keys` and
:func:`drivable_bev` add the agents and the drivable area at the ego's pose, through the cache's
own functions (``box_in_frame``, ``map_geometry``, ``rasterize`` of
:mod:`coirl.datamodules.prepare`).

``tests/test_sim.py`` checks these against the DataModule's batch of the same keyframe
(``tests/test_privileged.py`` the privileged keys).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from pyquaternion import Quaternion

from coirl.datamodules.nuscenes import IMAGENET_MEAN, IMAGENET_STD, normalisation, resize_rgb, view_lidar2img
from coirl.datamodules.prepare import (DEFAULT_SETTINGS, box_in_frame, ego_offsets, make_transform, map_geometry,
                                       rasterize)
from coirl.datamodules.schema import CAMERAS, agent_group
from coirl.datamodules.synth.frames import lidar_xy
from coirl.datamodules.synth.generate import ANNOTATION_RANGE, STEPS_PER_KEYFRAME
from coirl.datamodules.synth.rig import LIDAR_ROTATION, LIDAR_TRANSLATION, Calibration
from coirl.sim.agents import AgentTracks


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


def lidar_to_global(pose: tuple[float, float, float]) -> np.ndarray:
    """``[4, 4]`` lidar -> global of the rear-axle ``pose (x, y, yaw)``, as the cache's
    ``sensor_to_global`` composes the world's tables: the ego pose (at the rear axle, on the ground,
    yaw only) after the lidar's calibration."""
    q = Quaternion(axis=[0, 0, 1], angle=float(pose[2])).elements
    ego = make_transform([float(pose[0]), float(pose[1]), 0.0], q)
    return ego @ make_transform(LIDAR_TRANSLATION, LIDAR_ROTATION.elements)


def _annotated(tracks: AgentTracks, i: int, t: int, lidar: np.ndarray) -> bool:
    """Whether the world wrote agent ``i``'s annotation at step ``t`` (present, within
    ``ANNOTATION_RANGE`` of the lidar origin ``[2]``: :func:`coirl.datamodules.synth.generate.generate_scene`)."""
    t = min(t, tracks.x.shape[1] - 1)
    d = math.hypot(tracks.x[i, t] - lidar[0], tracks.y[i, t] - lidar[1])
    return bool(tracks.present[i, t]) and d <= ANNOTATION_RANGE


def _box(tracks: AgentTracks, i: int, t: int, g2l: np.ndarray) -> np.ndarray:
    """``(x, y, l, w, yaw)`` of agent ``i`` at step ``t`` in the frame of ``g2l``, as the annotation's
    (centre at half height, size ``w, l, h``, a yaw-only rotation) through the cache's ``box_in_frame``."""
    L, W, H = tracks.size[i]
    q = Quaternion(axis=[0, 0, 1], angle=float(tracks.yaw[i, t])).elements
    return box_in_frame(g2l, [tracks.x[i, t], tracks.y[i, t], H / 2], [W, L, H], q)


def agent_keys(tracks: AgentTracks, t: int, pose: tuple[float, float, float],
               agent_range: float = DEFAULT_SETTINGS["agent_range"]) -> dict[str, torch.Tensor]:
    """The privileged agent keys of a batch of one at step ``t`` (a keyframe), in the lidar frame of
    the rear-axle ``pose``, as the cache and the DataModule give them: agent_boxes ``[1, A, 5]``,
    agent_fut_boxes ``[1, A, 1, 5]`` and agent_fut_masks ``[1, A, 1]`` (the next keyframe, 0.5 s
    later, only: what the privileged velocity reads; the box itself where the agent is not annotated
    then), agent_cls ``[1, A]`` int64, agent_valid ``[1, A]`` (``A = max(1, agents)``, padding False).

    The agents are those the world annotates at ``t`` (present, within 60 m of the lidar) whose box
    lies within ``agent_range`` (Chebyshev), in the scene's order. Whether one is annotated at the
    next keyframe is judged from the lidar at ``pose`` (the ego's next pose is not known yet; the
    log judges it from the logged next pose, so an agent near 60 m may differ).
    """
    g2l = np.linalg.inv(lidar_to_global(pose))
    lidar = lidar_xy(*pose)
    boxes, fut, mask, cls = [], [], [], []
    for i in range(tracks.n_agents):
        if not _annotated(tracks, i, t, lidar):
            continue
        b = _box(tracks, i, t, g2l)
        if max(abs(b[0]), abs(b[1])) > agent_range:
            continue
        nxt = _annotated(tracks, i, t + STEPS_PER_KEYFRAME, lidar)
        boxes.append(b)
        fut.append(_box(tracks, i, t + STEPS_PER_KEYFRAME, g2l) if nxt else b)
        mask.append(float(nxt))
        cls.append(agent_group(tracks.category[i]))
    a = max(1, len(boxes))
    out = {"agent_boxes": torch.zeros(1, a, 5), "agent_fut_boxes": torch.zeros(1, a, 1, 5),
           "agent_fut_masks": torch.zeros(1, a, 1), "agent_cls": torch.zeros(1, a, dtype=torch.int64),
           "agent_valid": torch.zeros(1, a, dtype=torch.bool)}
    if boxes:
        n = len(boxes)
        out["agent_boxes"][0, :n] = torch.from_numpy(np.asarray(boxes, np.float32))
        out["agent_fut_boxes"][0, :n, 0] = torch.from_numpy(np.asarray(fut, np.float32))
        out["agent_fut_masks"][0, :n, 0] = torch.tensor(mask)
        out["agent_cls"][0, :n] = torch.tensor(cls)
        out["agent_valid"][0, :n] = True
    return out


def drivable_bev(location: str, pose: tuple[float, float, float], dataroot: str, maps: dict) -> torch.Tensor:
    """``[1, 200, 200]`` bool: the world's map around the rear-axle ``pose``, rasterised in its lidar
    frame as the cache does (:func:`coirl.datamodules.prepare.map_geometry` with the default layers,
    then ``rasterize``). ``maps``: the layers' indexes, filled on the first call (reuse it)."""
    geom, _ = map_geometry(location, DEFAULT_SETTINGS["map_layers"], DEFAULT_SETTINGS["fallback_layers"],
                           lidar_to_global(pose), maps, str(dataroot))
    return torch.from_numpy(rasterize(geom))[None]
