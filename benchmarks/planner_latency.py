"""Deployed-planner latency: the eager CoIRLModule.forward against its ``coirl export`` program.

    python benchmarks/planner_latency.py [--ckpt_path CKPT] [--batch 1] [--rounds 20]

Without ``--ckpt_path`` it builds the demo's model (configs/demo.yaml sizes, random weights).
Both are timed in interleaved rounds on the same inputs (machine noise hits both); medians per
sample are printed, with the largest difference between the two plans. onnxruntime is not a
dependency: it is reported as not measured when missing. Last line:
``exported_over_eager_latency: <ratio>`` (below 1: the exported program is faster).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.step_time import demo_config  # noqa: E402
from coirl.export import DeployedPlanner, example_inputs, export_planner, load_checkpoint, load_exported  # noqa: E402
from coirl.module import CoIRLModule  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt_path", default=None)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=20)
    args = ap.parse_args()
    if args.ckpt_path:
        m, size = load_checkpoint(args.ckpt_path)
        what = args.ckpt_path
    else:
        model_kw, data = demo_config()
        torch.manual_seed(0)
        m = CoIRLModule(**model_kw)
        size, what = tuple(data["image_size"]), "configs/demo.yaml model, random weights"
    m.eval()
    planner = DeployedPlanner(m)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        program = load_exported(export_planner(m, size, Path(tmp) / "planner.pt2"))
        t_export = time.perf_counter() - t0
    inputs = example_inputs(planner, size, args.batch)
    with torch.no_grad():
        eager_out, prog_out = planner(*inputs), program(*inputs)
        for _ in range(2):  # warm-up
            planner(*inputs), program(*inputs)
        times: dict[str, list[float]] = {"eager": [], "exported": []}
        for _ in range(args.rounds):
            for name, f in (("eager", planner), ("exported", program)):
                t0 = time.perf_counter()
                f(*inputs)
                times[name].append(time.perf_counter() - t0)
    per = {k: statistics.median(v) / args.batch for k, v in times.items()}
    print(f"[planner latency] {what}; image {size[0]}x{size[1]}, batch {args.batch}, {args.rounds} interleaved rounds, "
          f"{torch.get_num_threads()} torch threads; export + load took {t_export:.1f} s")
    print(f"    eager     {per['eager'] * 1e3:8.1f} ms per sample")
    print(f"    exported  {per['exported'] * 1e3:8.1f} ms per sample  (max |plan difference| "
          f"{(eager_out - prog_out).abs().max().item():.2e} m)")
    try:
        import onnxruntime  # noqa: F401
        print("    onnxruntime: installed, but the ONNX path is not measured by this script yet")
    except ImportError:
        print("    onnxruntime: not installed (optional), not measured")
    print(f"exported_over_eager_latency: {per['exported'] / per['eager']:.3f}")


if __name__ == "__main__":
    main()
