"""Deployed-planner latency: the eager CoIRLModule.forward against its ``coirl export`` program.

    python benchmarks/planner_latency.py [--ckpt_path CKPT] [--batch 1] [--rounds 20]

Without ``--ckpt_path`` it builds the demo's model (configs/demo.yaml sizes, random weights).
Both, and onnxruntime on the ONNX export (the optional ``onnx`` extra; reported as not
measured when missing), are timed in interleaved rounds on the same inputs (machine noise hits
all of them); medians per sample are printed, with the largest difference to the eager plan. Last line:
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
from coirl.export import (DeployedPlanner, example_inputs, export_planner, load_checkpoint, load_exported,  # noqa: E402
                          view_size)
from coirl.module import CoIRLModule  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt_path", default=None)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=20)
    args = ap.parse_args()
    if args.ckpt_path:
        m, data = load_checkpoint(args.ckpt_path)
        size = view_size(data)
        what = args.ckpt_path
    else:
        model_kw, data = demo_config()
        torch.manual_seed(0)
        m = CoIRLModule(**model_kw)
        size = view_size(data)  # the backbone's views
        what = "configs/demo.yaml model, random weights"
    m.eval()
    planner = DeployedPlanner(m.planner)
    inputs = example_inputs(planner, size, args.batch)
    runners = {"eager": planner}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        runners["exported"] = load_exported(export_planner(planner, size, Path(tmp) / "planner.pt2"))
        t_export = time.perf_counter() - t0
        onnx_note = onnx_runner(planner, size, Path(tmp) / "planner.onnx", planner.inputs, runners)
    with torch.no_grad():
        outs = {name: torch.as_tensor(f(*inputs)) for name, f in runners.items()}
        for _ in range(2):  # warm-up
            for f in runners.values():
                f(*inputs)
        times: dict[str, list[float]] = {name: [] for name in runners}
        for _ in range(args.rounds):
            for name, f in runners.items():
                t0 = time.perf_counter()
                f(*inputs)
                times[name].append(time.perf_counter() - t0)
    per = {k: statistics.median(v) / args.batch for k, v in times.items()}
    print(f"[planner latency] {what}; image {size[0]}x{size[1]}, batch {args.batch}, {args.rounds} interleaved rounds, "
          f"{torch.get_num_threads()} torch threads; export + load took {t_export:.1f} s")
    for name in runners:
        diff = "" if name == "eager" else f"  (max |plan difference| {(outs['eager'] - outs[name]).abs().max().item():.2e} m)"
        print(f"    {name:<12}{per[name] * 1e3:8.1f} ms per sample{diff}")
    if onnx_note:
        print(f"    onnxruntime: {onnx_note}")
    print(f"exported_over_eager_latency: {per['exported'] / per['eager']:.3f}")


def onnx_runner(planner, size, path: Path, names: list[str], runners: dict) -> str:
    """Add ``onnxruntime`` to ``runners`` (the ``onnx`` extra); returns why not when it cannot."""
    try:
        import onnxruntime as ort
    except ImportError:
        return "not installed (optional: pip install -e '.[onnx]'), not measured"
    try:
        export_planner(planner, size, path, fmt="onnx")
    except ValueError as err:
        return f"not measured: {err}"
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = torch.get_num_threads()
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def run(*inputs):
        return session.run(None, {n: x.numpy() for n, x in zip(names, inputs)})[0]

    runners["onnxruntime"] = run
    return ""


if __name__ == "__main__":
    main()
