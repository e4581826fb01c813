"""Reward speed: one sample's 192 trajectories x 6 steps x 64 agents.

Prints the median time of :func:`coirl.rewards.compute_rewards` (imitation +
oriented-box collision + map terms, torch backend, after warm-up), of the
release competition score of one plan (its raster collision check), and the
batched SAT collision's speed-up over a python-fcl loop on the same 73,728
box pairs (fcl objects built once per box, then ``fcl.collide`` per pair), with
the check that both give identical answers.  Last line:
``reward_ms_192x6x64: <value>``.

Usage: ``python benchmarks/rewards.py [--device cpu|cuda] [--runs 200] [--threads 1]``

``--threads`` (default 1) sets torch's intra-op threads: on a small shared CPU
box, multi-threaded ops stall for milliseconds whenever another process holds
the other cores, so one thread gives the stable, representative number.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from coirl.callbacks.competition_score import competition_score
from coirl.geometry import boxes_overlap, ego_boxes_from_plan
from coirl.rewards import RewardConfig, boxes_overlap_fcl, compute_rewards


def make_sample(device: str, m: int = 192, n: int = 6, a: int = 64, seed: int = 0) -> tuple[torch.Tensor, dict]:
    """A synthetic sample: M noisy copies of a forward expert plan among A moving agents."""
    g = torch.Generator().manual_seed(seed)
    expert = torch.stack([torch.randn(1, n, generator=g) * 0.2, 2.0 + torch.rand(1, n, generator=g)], -1)
    traj = expert[:, None] + torch.randn(1, m, n, 2, generator=g)
    start = torch.stack([torch.rand(a, generator=g) * 30 - 15, torch.rand(a, generator=g) * 60 - 20], -1)
    vel = torch.randn(a, 2, generator=g) * 1.5
    t = torch.arange(1, n + 1, dtype=torch.float32)[:, None]
    centres = start[:, None] + t * vel[:, None]  # [A, n, 2]
    size = torch.stack([torch.rand(a, generator=g) * 3 + 1.0, torch.rand(a, generator=g) + 0.8], -1)
    yaw = torch.atan2(vel[:, 1], vel[:, 0])
    boxes = torch.cat([centres, size[:, None].expand(a, n, 2), yaw[:, None, None].expand(a, n, 1)], -1)[None]
    drivable = torch.zeros(1, 200, 200, dtype=torch.bool)
    drivable[:, :, 80:120] = True  # a 20 m wide road along y
    batch = {
        "ego_fut_trajs": expert,
        "ego_fut_masks": torch.ones(1, n),
        "agent_fut_boxes": boxes,
        "agent_fut_masks": (torch.rand(1, a, n, generator=g) < 0.9).float(),
        "agent_valid": torch.ones(1, a, dtype=torch.bool),
        "agent_cls": torch.zeros(1, a, dtype=torch.long),  # vehicles, all in the metric's set: every agent counts
        "agent_eval_mask": torch.ones(1, a, dtype=torch.bool),
        "fut_valid_flag": torch.ones(1, dtype=torch.bool),
        "drivable_bev": drivable,
    }
    return traj.to(device), {k: v.to(device) for k, v in batch.items()}


def median_ms(fn, device: str, warmup: int, runs: int) -> float:
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: leave torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    traj, batch = make_sample(args.device)
    cfg = RewardConfig()
    with torch.no_grad():
        reward_ms = median_ms(lambda: compute_rewards(traj, batch, cfg), args.device, args.warmup, args.runs)
        ego = ego_boxes_from_plan(traj.cumsum(-2), traj)[:, :, None]  # [1, M, 1, n, 5]
        agents = batch["agent_fut_boxes"][:, None]  # [1, 1, A, n, 5]
        sat_ms = median_ms(lambda: boxes_overlap(ego, agents), args.device, args.warmup, args.runs)
        sat = boxes_overlap(ego, agents).cpu()
        release_ms = median_ms(lambda: competition_score(traj[:, 0], batch, kind="release"), args.device, args.warmup,
                               max(args.runs // 10, 5))
    n_pairs = sat.numel()
    fcl_times = []
    for _ in range(3):
        t0 = time.perf_counter()
        ref = boxes_overlap_fcl(ego.cpu(), agents.cpu())
        fcl_times.append((time.perf_counter() - t0) * 1e3)
    fcl_ms = statistics.median(fcl_times)
    mismatches = int((sat != ref).sum())

    print(f"device: {args.device}, torch threads: {torch.get_num_threads()}, runs: {args.runs} (median)")
    print(f"compute_rewards (imitation + collision[oriented] + map), 192 x 6 x 64: {reward_ms:.3f} ms")
    print(f"batched SAT collision, {n_pairs} box pairs: {sat_ms:.3f} ms ({sat.float().mean().item() * 100:.1f}% overlapping)")
    print(f"python-fcl loop, same pairs (median of 3): {fcl_ms:.1f} ms; mismatches: {mismatches}")
    print(f"collision speed-up over python-fcl: {fcl_ms / sat_ms:.0f}x")
    print(f"release competition score (ST-P3 raster on CPU, one plan, 64 agents x 6 steps): {release_ms:.3f} ms")
    if mismatches:
        raise SystemExit(f"benchmarks/rewards.py: SAT and python-fcl disagree on {mismatches} pairs")
    print(f"reward_ms_192x6x64: {reward_ms:.3f}")


if __name__ == "__main__":
    main()
