"""Data pipeline timings: synthesis, prepare, and DataModule throughput on a small synthetic world.

Usage: ``python benchmarks/data_pipeline.py [--scenes 8] [--preset bench] [--image-size 640 384]
[--batch-size 4] [--num-workers 0] [--prepare-workers N] [--dataroot DIR]``

Prints the synthesis time, the prepare (cache build) time, samples/s of one
cold epoch (JPEG decode + resize, filling the image cache) and of one warm
epoch (image-cache hits: the steady state of training); the last line is
``data_samples_per_s: <warm value>``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def epoch_rate(loader, check=None) -> tuple[float, int]:
    """(samples per second, samples) of one pass over ``loader``; ``check(batch)`` on the first batch."""
    t0, n = time.perf_counter(), 0
    for batch in loader:
        if check is not None and n == 0:
            check(batch)
        n += len(batch["token"])
    return n / (time.perf_counter() - t0), n


def main(argv: list[str] | None = None) -> float:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--preset", default="bench")
    ap.add_argument("--image-size", type=int, nargs=2, default=(640, 384), metavar=("W", "H"))
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--num-workers", type=int, default=0)
    ap.add_argument("--prepare-workers", type=int, default=None)
    ap.add_argument("--dataroot", default=None, help="existing dataroot to use instead of synthesizing")
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--train-step", choices=["demo", "paper"], default=None,
                    help="also time CoIRL-AD training steps of that model size on these batches and print "
                         "pipeline samples/s over the step's consumption (last line data_over_consumption)")
    args = ap.parse_args(argv)

    from coirl.datamodules import NuScenesDataModule, check_batch, prepare

    with tempfile.TemporaryDirectory(prefix="coirl-bench-") as tmp:
        root = Path(args.dataroot) if args.dataroot else Path(tmp) / "world"
        if args.dataroot is None:
            from coirl.datamodules.synth import synthesize

            t0 = time.perf_counter()
            synthesize(root, preset=args.preset, seed=0, scenes=args.scenes, version=args.version)
            print(f"synthesis_s: {time.perf_counter() - t0:.2f} ({args.scenes} scenes, preset {args.preset})")
        cache_dir = Path(tmp) / "cache"
        t0 = time.perf_counter()
        path = prepare(root, args.version, cache_dir, num_workers=args.prepare_workers, progress=False)
        print(f"prepare_s: {time.perf_counter() - t0:.2f} ({path.name})")
        dm = NuScenesDataModule(dataroot=str(root), version=args.version, cache_dir=str(cache_dir),
                                image_size=tuple(args.image_size), batch_size=args.batch_size,
                                num_workers=args.num_workers, train_split="train", val_split="train")
        dm.prepare_data()
        dm.setup("fit")
        cold, n = epoch_rate(dm.train_dataloader(), check=check_batch)
        print(f"cold_epoch_samples_per_s: {cold:.1f} ({n} samples, decode + resize + image-cache fill)")
        warm, _ = epoch_rate(dm.train_dataloader())
        print(f"warm_epoch_samples_per_s: {warm:.1f} (image cache hits)")
        print(f"data_samples_per_s: {warm:.1f}")
        if args.train_step:
            consumption = train_consumption(args.train_step, next(iter(dm.train_dataloader())))
            print(f"training consumption ({args.train_step} CoIRL-AD, batch {args.batch_size}, "
                  f"{args.image_size[0]}x{args.image_size[1]}): {consumption:.1f} samples/s")
            print(f"data_over_consumption: {warm / consumption:.2f}")
    return warm


def train_consumption(size: str, batch: dict, steps: int = 3) -> float:
    """Samples per second that CoIRL-AD training steps of model ``size`` consume on ``batch``."""
    import sys

    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.step_time import SIZES, build, one_step

    torch.set_flush_denormal(True)
    m, opts = build("coirl", SIZES[size])
    one_step(m, opts, batch)
    t0 = time.perf_counter()
    for _ in range(steps):
        one_step(m, opts, batch)
    return steps * len(batch["token"]) / (time.perf_counter() - t0)


if __name__ == "__main__":
    main()
