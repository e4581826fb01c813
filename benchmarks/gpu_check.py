"""GPU check, one run: CoIRL-AD / LAW training-step time and memory at the paper's size, where the
CoIRL-AD step goes, and the deployed planner's latency. Writes the GPU section of docs/performance.md.

    python benchmarks/gpu_check.py [--image 640x384] [--batch 4] [--steps 10] [--out docs/performance.md]
    python benchmarks/gpu_check.py --cpu-smoke --out /tmp/performance.md   # reduced CPU run (the test's)

On synthetic batches (``tests/batch_factory.make_batch``, 16 agents) at ``--image`` (default the
paper's 640 x 384, 6 views, frames T and T-3), with the models of configs/law.yaml and
configs/coirl.yaml as ``coirl fit`` composes them (random backbone weights):

* training-step time (forward, backward, clip, optimisers: ``benchmarks/step_time.py``'s
  :class:`DemoRun`), LAW and CoIRL-AD steps interleaved round by round, in fp32 (Lightning's
  ``32-true``: no TF32) and bf16-mixed (the forward under ``torch.autocast(bfloat16)``, as
  Lightning's ``bf16-mixed``), at batch 1 (the paper's per-GPU batch) and ``--batch``; medians,
  the ratio CoIRL-AD / LAW and samples/s;
* peak memory of two steps of each model alone (``torch.cuda.max_memory_allocated``, reset per
  setting: weights, AdamW state and activations), against an 80 GB card;
* one profiled CoIRL-AD step (:class:`PartTimer`, synchronised around each part, which slows
  the step a little): backbone, latent decoders, world model on frame T-3 (L_wm), imagination
  (the world model on the K x G imagined samples), critics, rewards, as shares of the forward;
  forward, backward and optimiser as shares of the step;
* the deployed planner (CoIRL-AD's encoder + IL actor, fp32, batch 1): eager, torch.export and
  ONNX Runtime with its CUDA provider where onnxruntime has one (``onnxruntime-gpu``), inputs
  and outputs bound on the device; medians of ``--rounds`` interleaved calls.

It replaces the marked GPU section of ``--out`` (card, torch, CUDA and ``git rev-parse --short
HEAD`` stated there) and prints ``name: value`` lines; the last is
``coirl_over_law_step_ratio_bf16: <x>`` (batch 1). ``--cpu-smoke`` runs the same code on CPU at
the test sizes (tests/configs/tiny.yaml's model, 96 x 56 views, batch 1 and 2, 1 step, fp32 only,
one thread, no ONNX export): a check that the script works, not a measurement; it needs ``--out``.
"""

from __future__ import annotations

import argparse
import copy
import gc
import math
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import coirl.objective  # noqa: E402
from benchmarks.step_time import DEVICE, DemoRun, Setting, model_parts, sync, threads  # noqa: E402
from coirl.config import UserError  # noqa: E402
from coirl.export import DeployedPlanner, example_inputs, export_planner, load_exported  # noqa: E402
from coirl.module import CoIRLModule  # noqa: E402

CONFIGS = {"law": "configs/law.yaml", "coirl": "configs/coirl.yaml"}
LABEL = {"law": "LAW", "coirl": "CoIRL-AD"}
PRECISIONS = {"fp32": "32-true", "bf16": "bf16-mixed"}
CARD_GB = 80  # the card the memory is judged against (GB = 1e9 bytes)
BEGIN, END = "<!-- gpu_check: begin -->", "<!-- gpu_check: end -->"
WM_LOSS, IMAGINATION = "world model (L_wm, frame T-3)", "imagination (world model on K x G samples)"
SMOKE = {"image": (96, 56), "steps": 1, "batch": 2, "rounds": 2}


def model_kwargs(smoke: bool) -> dict[str, dict]:
    """CoIRLModule kwargs of LAW and CoIRL-AD as ``coirl fit --config C`` composes them, random
    backbone weights; ``smoke``: with tests/configs/tiny.yaml's model sizes."""
    import yaml

    from coirl.lightning_cli import compose

    tiny = yaml.safe_load((ROOT / "tests" / "configs" / "tiny.yaml").read_text())["model"] if smoke else {}
    out = {}
    for kind, path in CONFIGS.items():
        kw = compose(["--config", str(ROOT / path)])["model"]
        out[kind] = {**kw, **tiny, "backbone_weights": None}
    return out


def free() -> None:
    gc.collect()
    if DEVICE.type == "cuda":
        torch.cuda.empty_cache()


def run_for(kw: dict, precision: str, batch: int, image: tuple[int, int]) -> DemoRun:
    setting = Setting(f"{precision} b{batch}", image, batch, precision=PRECISIONS[precision])
    return DemoRun(setting, kw, past=int(kw.get("num_past_frames", 0)))


def coirl_profile(run: DemoRun) -> dict[str, float]:
    """Seconds per part of one CoIRL-AD step: the world model's calls split by their inputs
    (imagined states are ``[B, K, G, N_t, D]``), the rewards timed as a function."""
    parts = {}
    for k, mods in model_parts(run.m).items():
        parts.update({WM_LOSS: mods, IMAGINATION: []} if k == "world model" else {k: mods})  # (the table's order)

    def route(name: str, args) -> str:
        return IMAGINATION if name == WM_LOSS and args[0].dim() > 3 else name

    return run.profile(parts=parts, route=route, functions={"rewards": (coirl.objective, "compute_rewards")},
                       rest="rest of forward (heads, sampling, losses)")


def failure(err: BaseException) -> str:
    """One line for the table; the traceback goes to stderr (one failed setting keeps the others)."""
    if isinstance(err, torch.cuda.OutOfMemoryError):
        return "out of memory"
    traceback.print_exc()
    return f"failed: {type(err).__name__}: {(str(err).splitlines() or [''])[0][:120]}"


def measure_steps(kws: dict[str, dict], precision: str, batch: int, image: tuple[int, int], steps: int) -> dict:
    """Median step seconds of LAW and CoIRL-AD (interleaved) and the CoIRL-AD profile, or
    ``{"error": why}``."""
    try:
        runs = {k: run_for(kw, precision, batch, image) for k, kw in kws.items()}
        for _ in range(2):  # warm-up: kernels chosen, AdamW state allocated
            for r in runs.values():
                r.step()
        times: dict[str, list[float]] = {k: [] for k in runs}
        for _ in range(steps):
            for k, r in runs.items():
                times[k].append(r.step()["step"])
        out = {k: statistics.median(v) for k, v in times.items()}
        out["profile"] = coirl_profile(runs["coirl"])
        return out
    except Exception as err:  # noqa: BLE001 - see failure()
        return {"error": failure(err)}
    finally:
        runs = None
        free()


def peak_gib(kw: dict, precision: str, batch: int, image: tuple[int, int]) -> float:
    """Peak allocated GiB over two steps of one model alone (nan off CUDA or on failure, inf on OOM)."""
    if DEVICE.type != "cuda":
        return math.nan
    free()
    torch.cuda.reset_peak_memory_stats()
    try:
        run = run_for(kw, precision, batch, image)
        run.step()
        run.step()
        return torch.cuda.max_memory_allocated() / 2**30
    except Exception as err:  # noqa: BLE001 - see failure()
        return math.inf if failure(err) == "out of memory" else math.nan
    finally:
        run = None
        free()


def ort_runner(path: Path, names: list[str], provider: str):
    """An ONNX Runtime session of ``path`` on ``provider``, inputs and output bound on DEVICE."""
    import numpy as np
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=[provider])
    dev = "cuda" if DEVICE.type == "cuda" else "cpu"

    def run(*inputs: torch.Tensor) -> torch.Tensor:
        binding = session.io_binding()
        for name, x in zip(names, inputs):
            binding.bind_input(name, dev, 0, np.float32, list(x.shape), x.data_ptr())
        binding.bind_output("plan", dev)
        session.run_with_iobinding(binding)
        return torch.from_numpy(binding.copy_outputs_to_cpu()[0])

    return run


def onnx_provider(smoke: bool) -> tuple[str | None, str]:
    """ONNX Runtime's provider for DEVICE (CUDA on a GPU), or None and why not."""
    if smoke:
        return None, "not measured in the CPU smoke run (the ONNX export alone takes ~30 s on CPU; tests/test_export.py covers it)"
    try:
        import onnx  # noqa: F401
        import onnxruntime as ort
        import onnxscript  # noqa: F401
    except ImportError as err:
        return None, f"not measured: {err.name} missing (pip install -e '.[onnx]')"
    want = "CUDAExecutionProvider" if DEVICE.type == "cuda" else "CPUExecutionProvider"  # (CPU: --cpu-smoke skips)
    if want not in ort.get_available_providers():
        return None, f"not measured: onnxruntime has no {want} (pip install onnxruntime-gpu)"
    return want, ""


def latency(kw: dict, image: tuple[int, int], rounds: int, smoke: bool = False) -> tuple[dict[str, float], dict[str, str]]:
    """Milliseconds per call of the deployed planner at batch 1 (eager, torch.export, ONNX
    Runtime), and a note per runner that was not measured or disagrees with eager."""
    torch.manual_seed(0)
    planner = DeployedPlanner(CoIRLModule(**kw).planner).to(DEVICE)
    inputs = tuple(x.to(DEVICE).contiguous() for x in example_inputs(planner, image, 1))
    runners, notes = {"eager": planner}, {}
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        try:
            runners["torch.export"] = load_exported(export_planner(planner, image, Path(tmp) / "planner.pt2"))
        except Exception as err:  # noqa: BLE001 - reported in the table, the rest still measured
            notes["torch.export"] = f"failed: {type(err).__name__}: {str(err).splitlines()[0][:120]}"
        provider, why = onnx_provider(smoke)
        if provider is None:
            notes["onnxruntime"] = why
        else:
            try:  # traced on CPU: an ONNX file does not depend on the tracing device
                path = export_planner(copy.deepcopy(planner).cpu(), image, Path(tmp) / "planner.onnx", fmt="onnx")
                runners["onnxruntime"] = ort_runner(path, planner.inputs, provider)
            except Exception as err:  # noqa: BLE001
                notes["onnxruntime"] = f"failed: {type(err).__name__}: {str(err).splitlines()[0][:120]}"
        ref = planner(*inputs).cpu()
        for name, f in runners.items():
            diff = (torch.as_tensor(f(*inputs)).cpu() - ref).abs().max().item()
            if diff > 1e-3:
                notes[name] = f"plan differs from eager by {diff:.1e} m"
        times: dict[str, list[float]] = {k: [] for k in runners}
        for i in range(rounds + 3):  # 3 warm-up rounds
            for name, f in runners.items():
                sync()
                t0 = time.perf_counter()
                f(*inputs)
                sync()
                if i >= 3:
                    times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) * 1e3 for k, v in times.items()}, notes


def machine(commit: str | None = None) -> dict[str, str]:
    """The card, torch, CUDA, date and commit (``commit``, else ``git rev-parse --short HEAD`` and
    ``-dirty`` for uncommitted changes to tracked files)."""
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    sha = commit or git("rev-parse", "--short", "HEAD") or "unknown (no git: pass --commit)"
    dirty = not commit and bool(git("status", "--porcelain", "--untracked-files=no"))
    card = torch.cuda.get_device_name(0) if DEVICE.type == "cuda" else "CPU (smoke run)"
    return {"card": card, "torch": torch.__version__, "cuda": str(torch.version.cuda),
            "commit": sha + ("-dirty" if dirty else ""), "date": time.strftime("%Y-%m-%d")}


def fmt(x: float, unit: str = "", digits: int = 1) -> str:
    if isinstance(x, str):
        return x
    if math.isinf(x):
        return "OOM"
    return "n/a" if math.isnan(x) else f"{x:.{digits}f}{unit}"


def section(res: dict, lat: dict, notes: dict, info: dict, command: str, smoke: bool) -> str:
    """The marked GPU section of docs/performance.md."""
    lines = [BEGIN, "## GPU", ""]
    if smoke:
        lines += ["**CPU smoke run of `benchmarks/gpu_check.py` (test sizes): not a measurement.**", ""]
    lines += [f"Measured by `{command}` on {info['card']}, torch {info['torch']} (CUDA {info['cuda']}), "
              f"commit {info['commit']}, {info['date']}. Synthetic batches, 6 views at {res['image']}, random "
              "backbone weights; fp32 is Lightning's `32-true` (no TF32), bf16 its `bf16-mixed` (autocast). "
              f"Step: median of {res['steps']} interleaved steps after 2 warm-up steps. Peak: "
              "`torch.cuda.max_memory_allocated` over two steps of one model alone (weights, AdamW state, "
              f"activations), as a share of an {CARD_GB} GB card.", "",
              "| precision | batch | LAW step | CoIRL-AD step | CoIRL-AD / LAW | LAW samples/s | CoIRL-AD samples/s "
              "| LAW peak | CoIRL-AD peak |", "|---|---|---|---|---|---|---|---|---|"]
    for (prec, b), r in res["settings"].items():
        peaks = ["n/a" if math.isnan(r[f"peak_{k}"]) else
                 f"{fmt(r[f'peak_{k}'], ' GiB')} ({fmt(100 * r[f'peak_{k}'] * 2**30 / (CARD_GB * 1e9), ' %', 0)})"
                 for k in ("law", "coirl")]
        if "error" in r:
            lines.append(f"| {prec} | {b} | {r['error']} | | | | | {peaks[0]} | {peaks[1]} |")
            continue
        lines.append(f"| {prec} | {b} | {r['law'] * 1e3:.1f} ms | {r['coirl'] * 1e3:.1f} ms | {r['coirl'] / r['law']:.3f} "
                     f"| {b / r['law']:.2f} | {b / r['coirl']:.2f} | {peaks[0]} | {peaks[1]} |")
    profiled = [(key, r["profile"]) for key, r in res["settings"].items() if "profile" in r]
    if profiled:
        lines += ["", "One profiled CoIRL-AD step (synchronised around each part): forward parts as % of the "
                  "forward; forward, backward, optimiser as % of the step.", "",
                  "| part | " + " | ".join(f"{p} b{b}" for (p, b), _ in profiled) + " |",
                  "|---|" + "---|" * len(profiled)]
        for part in shares(profiled[0][1]):
            lines.append(f"| {part} | " + " | ".join(f"{shares(prof)[part]:.1f} %" for _, prof in profiled) + " |")
    lines += ["", f"Deployed planner (CoIRL-AD's encoder + IL actor), fp32, batch 1, median of {res['rounds']} "
              "interleaved calls after 3 warm-up rounds:", "",
              "| eager | torch.export | ONNX Runtime |", "|---|---|---|",
              "| " + " | ".join(f"{lat[k]:.2f} ms" if k in lat else "n/a" for k in ("eager", "torch.export", "onnxruntime"))
              + " |"]
    lines += [f"", *[f"* {k}: {v}" for k, v in notes.items()]] if notes else []
    return "\n".join([*lines, "", END])


def shares(prof: dict[str, float]) -> dict[str, float]:
    """Percentages: the forward's parts of the forward, then forward / backward / optimiser of the step."""
    tail = {k: v for k, v in prof.items() if k == "backward" or k.startswith("optimiser")}
    fwd = {k: v for k, v in prof.items() if k not in tail}
    f_total, step = sum(fwd.values()), sum(prof.values())
    out = {k: 100 * v / f_total for k, v in fwd.items()}
    out["forward (of the step)"] = 100 * f_total / step
    out.update({f"{k} (of the step)": 100 * v / step for k, v in tail.items()})
    return out


def write_section(path: Path, text: str) -> None:
    """Replace the marked section of ``path`` with ``text`` (appended when it has none)."""
    from coirl.atomic import atomic_write_text

    doc = path.read_text() if path.is_file() else ""
    if BEGIN in doc and END in doc:
        doc = doc[:doc.index(BEGIN)] + text + doc[doc.index(END) + len(END):]
    else:
        doc = doc.rstrip("\n") + ("\n\n" if doc else "") + text + "\n"
    atomic_write_text(path, doc)


def parse_image(value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise UserError(f"--image {value!r}: expected WxH, e.g. 640x384") from None
    if w < 32 or h < 32:
        raise UserError(f"--image {value}: each side must be at least 32 pixels")
    return w, h


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--image", default="640x384", help="WxH of each view (default: the paper's 640x384)")
    ap.add_argument("--batch", type=int, default=4, help="the second batch size measured (the first is 1)")
    ap.add_argument("--steps", type=int, default=10, help="interleaved timed steps per setting")
    ap.add_argument("--rounds", type=int, default=50, help="interleaved timed calls of the deployed planner")
    ap.add_argument("--out", default=None, help="the Markdown file whose GPU section is replaced "
                                                "(default docs/performance.md; required with --cpu-smoke)")
    ap.add_argument("--commit", default=None, help="the commit to state (default: git rev-parse --short HEAD; "
                                                   "for a copy of the tree without .git)")
    ap.add_argument("--cpu-smoke", action="store_true", help="reduced CPU run (test sizes, fp32, 1 step)")
    args = ap.parse_args(argv)
    image = parse_image(args.image)
    if args.batch < 1 or args.steps < 1 or args.rounds < 1:
        raise UserError("--batch, --steps and --rounds must be >= 1")
    if args.cpu_smoke:
        if args.out is None:
            raise UserError("--cpu-smoke needs --out: its numbers are not measurements, so not docs/performance.md's")
        image, args.steps, args.batch, args.rounds = SMOKE["image"], SMOKE["steps"], SMOKE["batch"], SMOKE["rounds"]
    elif DEVICE.type != "cuda":
        raise UserError("no CUDA device: run on a GPU machine, or --cpu-smoke (with --out) for the reduced CPU check")
    out = Path(args.out) if args.out else ROOT / "docs" / "performance.md"
    command = "python benchmarks/gpu_check.py " + " ".join(argv if argv is not None else sys.argv[1:])
    with threads(1 if args.cpu_smoke else None):  # the smoke check: one thread on cores other work may share
        return measure_all(args, image, out, command.strip())


def measure_all(args: argparse.Namespace, image: tuple[int, int], out: Path, command: str) -> dict[str, float]:
    """Every measurement, printed and written to ``out``'s GPU section; returns the printed values."""
    t_start = time.perf_counter()
    torch.set_flush_denormal(True)  # as CoIRLModule.setup does
    torch.manual_seed(0)
    kws = model_kwargs(args.cpu_smoke)
    precisions = ["fp32"] if DEVICE.type != "cuda" else ["fp32", "bf16"]
    batches = list(dict.fromkeys([1, args.batch]))
    settings: dict[tuple[str, int], dict] = {}
    for prec in precisions:
        for b in batches:
            r = measure_steps(kws, prec, b, image, args.steps)
            for k, kw in kws.items():
                r[f"peak_{k}"] = peak_gib(kw, prec, b, image)
            settings[(prec, b)] = r
    lat, notes = latency(kws["coirl"], image, args.rounds, args.cpu_smoke)

    printed: dict[str, float] = {}

    def say(name: str, value: float) -> None:
        printed[name] = value
        print(f"{name}: {value:.4g}" if isinstance(value, float) else f"{name}: {value}")

    info = machine(args.commit)
    for k in ("card", "torch", "cuda", "commit"):
        print(f"{k}: {info[k]}")
    print(f"image: {image[0]}x{image[1]}")
    for (prec, b), r in settings.items():
        tag = f"{prec}_b{b}"
        for k in ("law", "coirl"):
            say(f"{k}_peak_gib_{tag}", r[f"peak_{k}"])
        if "error" in r:
            print(f"step_{tag}: {r['error']}")
            continue
        for k in ("law", "coirl"):
            say(f"{k}_step_ms_{tag}", r[k] * 1e3)
            say(f"{k}_samples_per_s_{tag}", b / r[k])
        say(f"coirl_over_law_step_ratio_{tag}", r["coirl"] / r["law"])
        for part, pct in shares(r["profile"]).items():
            say(f"coirl_share_pct_{tag}_{part.split(' (')[0].replace(' ', '_')}", pct)
    for k, v in lat.items():
        say(f"planner_latency_ms_{k.replace('.', '_')}", v)
    for k, v in notes.items():
        print(f"planner_latency_{k.replace('.', '_')}_note: {v}")
    res = {"image": f"{image[0]} x {image[1]}", "steps": args.steps, "rounds": args.rounds, "settings": settings}
    write_section(out, section(res, lat, notes, info, command, args.cpu_smoke))
    print(f"GPU section written to {out}")
    say("gpu_check_seconds", time.perf_counter() - t_start)
    for prec in ("fp32", "bf16"):  # batch 1, the paper's per-GPU batch; the last line is bf16's
        r = settings.get((prec, 1), {})
        say(f"coirl_over_law_step_ratio_{prec}", r["coirl"] / r["law"] if "coirl" in r else math.nan)
    return printed


if __name__ == "__main__":
    try:
        main()
    except UserError as err:
        print(f"gpu_check: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
