"""Peak memory of a training step, CoIRL-AD / LAW, same model sizes, measured in one run.

Each model runs in a fresh subprocess (so peaks do not mix): on GPU the peak of
``torch.cuda.max_memory_allocated`` over two steps; on CPU the growth of peak RSS
(``ru_maxrss``) from just before the first step to after the second.

    python benchmarks/step_memory.py [--size demo|paper]

Last line: ``step_memory_ratio_<size>: <value>``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(kind: str, size: str, image: str) -> None:
    import torch

    sys.path.insert(0, str(ROOT))
    from benchmarks.step_time import SIZES, build, one_step
    from tests.batch_factory import make_batch

    torch.set_flush_denormal(True)
    w, h = map(int, image.split("x"))
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    batch = make_batch(B=8 if size == "demo" else 1, A=16, H=h, W=w)
    m, opts = build(kind, SIZES[size])  # build() already moved it to the device
    batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if dev == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for _ in range(2):
        one_step(m, opts, batch)
    if dev == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
    print(json.dumps({"peak_mib": peak, "device": dev}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="demo", choices=["demo", "paper"])
    ap.add_argument("--image", default=None, help="WxH (default 192x112 demo, 320x192 paper on CPU)")
    ap.add_argument("--child", default=None)
    args = ap.parse_args()
    image = args.image or ("192x112" if args.size == "demo" else "320x192")
    if args.child:
        child(args.child, args.size, image)
        return
    peaks = {}
    for kind in ("law", "coirl"):
        out = subprocess.run([sys.executable, __file__, "--size", args.size, "--image", image, "--child", kind],
                             capture_output=True, text=True, check=True, env=dict(os.environ))
        res = json.loads(out.stdout.strip().splitlines()[-1])
        peaks[kind] = res["peak_mib"]
        print(f"[{args.size}] {kind}: peak step memory {res['peak_mib']:.1f} MiB on {res['device']} (images {image})")
    print(f"step_memory_ratio_{args.size}: {peaks['coirl'] / max(peaks['law'], 1e-9):.3f}")


if __name__ == "__main__":
    main()
