"""``coirl data synth|prepare|longtail|ceilings``: the data tools."""

from __future__ import annotations

import argparse
import re

from coirl.config import UserError


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="coirl data", description="synthetic world, preparation, long-tail subsets")
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("synth", help="write a synthetic world in the nuScenes format")
    s.add_argument("--out", required=True)
    s.add_argument("--preset", default="demo", choices=["demo", "demo_recovery", "bench"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--scenes", type=int, default=None)
    s.add_argument("--image-size", default=None, help="WxH, e.g. 400x224")
    s.add_argument("--version", default="v1.0-synth")
    s.add_argument("--workers", type=int, default=None)
    s.add_argument("--overwrite", action="store_true")
    p = sub.add_parser("prepare", help="build the per-sample cache through nuscenes-devkit")
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=None)
    lt = sub.add_parser("longtail", help="the paper's symmetric long-tail subsets from prediction files")
    lt.add_argument("--pred", action="append", required=True, help="prediction JSON written by `coirl test` (repeat)")
    lt.add_argument("--kind", required=True, choices=["l2", "collision"])
    lt.add_argument("--out", required=True)
    lt.add_argument("--actor", default="il")
    c = sub.add_parser("ceilings", help="predictability ceilings of a world: simple predictors' val L2")
    c.add_argument("--dataroot", required=True)
    c.add_argument("--version", default="v1.0-synth")
    c.add_argument("--train-split", default="train")
    c.add_argument("--val-split", default="val")
    c.add_argument("--holdout-scenes", type=int, default=0, help="as --data.holdout_scenes of the run compared")
    return ap


def image_size(text: str | None) -> tuple[int, int] | None:
    """``"WxH"`` -> ``(W, H)``; None for None."""
    if not text:
        return None
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m:
        raise UserError(f"--image-size {text!r}: expected WxH, e.g. 400x224")
    return int(m.group(1)), int(m.group(2))


def data_main(argv: list[str]) -> None:
    args = parser().parse_args(argv)
    if args.cmd == "synth":
        from coirl.datamodules.synth import synthesize

        kw = {"overwrite": True} if args.overwrite else {}
        out = synthesize(args.out, preset=args.preset, seed=args.seed, scenes=args.scenes,
                         image_size=image_size(args.image_size), version=args.version, workers=args.workers, **kw)
        print(f"synthetic world written to {out}")
    elif args.cmd == "prepare":
        from coirl.datamodules import prepare

        print(f"cache written to {prepare(args.dataroot, args.version, args.out, num_workers=args.workers)}")
    elif args.cmd == "ceilings":
        from coirl.experiments.ceilings import ceilings, format_ceilings
        from coirl.datamodules import NuScenesDataModule

        dm = NuScenesDataModule(dataroot=args.dataroot, version=args.version, train_split=args.train_split,
                                val_split=args.val_split, holdout_scenes=args.holdout_scenes, image_cache=False)
        train, val = dm.indices("train"), dm.indices("val")  # loads (and if needed builds) the cache
        print(format_ceilings(ceilings(dm.cache.arrays, train, val)))
    else:
        from coirl.datamodules import build_longtail

        tokens = build_longtail(args.pred, args.kind, args.out, actor=args.actor)
        print(f"{len(tokens)} tokens written to {args.out}")
