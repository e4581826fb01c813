"""Random but schema-valid batches (datamodules/schema.py) for tests that need no dataset."""

from __future__ import annotations

import math

import torch

from coirl.datamodules.schema import BEV_SIZE, CAMERAS, N_FUTURE

VIEW_YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)  # degrees, CCW from forward (+y), CAMERAS order


def lidar2img_rig(width: int, height: int) -> torch.Tensor:
    """``[V, 4, 4]`` lidar -> pixel for 6 horizontal cameras 1.5 m up, nuScenes-like yaws."""
    mats = []
    f = 0.8 * width
    K = torch.tensor([[f, 0, width / 2, 0], [0, f, height / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float32)
    for yaw in VIEW_YAWS:
        t = math.radians(yaw)
        z = torch.tensor([-math.sin(t), math.cos(t), 0.0])
        x = torch.tensor([math.cos(t), math.sin(t), 0.0])
        y = torch.tensor([0.0, 0.0, -1.0])
        R = torch.stack([x, y, z], dim=1)  # camera -> lidar
        T = torch.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ torch.tensor([0.0, 0.0, 1.5])
        mats.append(K @ T)
    return torch.stack(mats)


def make_batch(B: int = 2, A: int = 4, H: int = 32, W: int = 48, seed: int = 0, past: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    V, n = len(CAMERAS), N_FUTURE
    speed = 2.0 + 3.0 * torch.rand(B, 1, generator=g)
    fut = torch.zeros(B, n, 2)
    fut[..., 1] = speed
    fut[..., 0] = 0.2 * torch.randn(B, n, generator=g)
    rig = lidar2img_rig(W, H)
    boxes = torch.zeros(B, A, 5)
    boxes[..., 0] = 8 * torch.randn(B, A, generator=g)
    boxes[..., 1] = 20 * torch.rand(B, A, generator=g) + 5
    boxes[..., 2], boxes[..., 3], boxes[..., 4] = 4.5, 1.9, math.pi / 2
    fut_boxes = boxes[:, :, None, :].repeat(1, 1, n, 1)
    fut_boxes[..., 1] += torch.arange(1, n + 1).float() * 1.5
    bev = torch.zeros(B, BEV_SIZE, BEV_SIZE, dtype=torch.bool)
    bev[:, :, 80:120] = True  # a 20 m wide road along y
    batch = {
        "img": torch.randn(B, V, 3, H, W, generator=g),
        "img_prev": torch.randn(B, V, 3, H, W, generator=g),
        "lidar2img": rig.expand(B, -1, -1, -1).clone(),
        "lidar2img_prev": rig.expand(B, -1, -1, -1).clone(),
        "has_prev": torch.ones(B, dtype=torch.bool),
        "ego_fut_trajs": fut,
        "ego_fut_masks": torch.ones(B, n),
        "fut_valid_flag": torch.ones(B, dtype=torch.bool),
        "ego_fut_cmd": torch.nn.functional.one_hot(torch.full((B,), 2), 3).float(),
        "ego_his_trajs": fut[:, :2].clone(),
        "ego_his_trajs_prev": fut[:, :2].clone(),
        "ego_fut_trajs_prev": fut.clone(),
        "ego_fut_masks_prev": torch.ones(B, n),
        "ego_fut_cmd_prev": torch.nn.functional.one_hot(torch.full((B,), 2), 3).float(),
        "agent_boxes": boxes,
        "agent_fut_boxes": fut_boxes,
        "agent_fut_masks": torch.ones(B, A, n),
        "agent_valid": torch.ones(B, A, dtype=torch.bool),
        "agent_cls": torch.zeros(B, A, dtype=torch.long),
        "agent_num_pts": torch.full((B, A), 10, dtype=torch.long),
        "agent_eval_mask": torch.ones(B, A, dtype=torch.bool),
        "drivable_bev": bev,
        "token": [f"tok{seed}_{i}" for i in range(B)],
        "scene": ["scene-0001"] * B,
        "location": ["boston-seaport"] * B,
    }
    if past:
        batch["img_past"] = torch.randn(B, past, V, 3, H, W, generator=g)
        batch["img_prev_past"] = torch.randn(B, past, V, 3, H, W, generator=g)
    return batch
