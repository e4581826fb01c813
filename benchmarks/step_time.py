"""Training-step time CoIRL-AD / LAW on the same model sizes, measured in one run.

Interleaves LAW and CoIRL-AD steps (so machine noise hits both), reports the
median step time of each, a profile of one CoIRL-AD step (backbone, world-model
imagination, critic, rewards) and the deployed-planner latency ratio.
Paper: 2.0 (Table "Training time"); target: at most 1.3.

    python benchmarks/step_time.py [--sizes demo paper] [--steps 5] [--perceptions cameras privileged blind]
                                   [--horizons 1 2 4] [--no-profile]

``--horizons``: CoIRL-AD with ``model.imagination_horizon`` H (issue 31: G chains of H re-plans in
the world model), each H interleaved with LAW and H = 1 in the same rounds; one line
``step_time_ratio_<size>_H<h>`` each. ``--sizes tiny`` is a size for checking that the script
runs (seconds on a CPU), no figure to report.

``--perceptions``: also time LAW and CoIRL-AD with ``model.perception`` privileged / blind (no
image backbone; docs/perception.md) in the same interleaved rounds, each beside the camera path
of the same size (``x cameras``: how many times faster its step is).

On CPU the paper config runs at a reduced image size (--paper-image WxH,
default 320x192): stated in the output. Last line: ``step_time_ratio_<last size>: <value>``.

With ``demo`` in ``--sizes`` it also measures the training throughput (samples/s, data
loading excluded) of issue 14's baseline, the demo step as it stood at commit 2dfa980
(``old``: 192 x 112 views, small_cnn [16, 32, 64, 96], per-parameter AdamW, GroundMotion
window x +-12 m and clip 1.0), against configs/demo.yaml as it is today (``today``: its
``data.crop_top`` applied to the views' height) and candidates that change one thing of
today's: another image height (``--crop-height``; speed only), ``channels_last``, one
intra-op thread, twice the batch, and ``torch.compile`` of the encoder with ``--compile``.
All are built and run in one process, their steps interleaved round by round, so load from
other processes hits all of them; medians are reported, with ``x old`` and ``x today``.
Each step's CPU time is reported too: for a 1-thread setting it is the step's time on an
idle core whatever the load, so those columns compare the sizes without the load's noise.
Then a CPU-time profile (backbone, latent decoders, world model, critics, the rest of the
forward, backward, optimiser) of the old step, today's, today's at 1 thread and the best
1-thread setting. ``demo_speedup_today_vs_old`` is the issue's figure.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from coirl.module import CoIRLModule  # noqa: E402
from tests.batch_factory import make_batch  # noqa: E402

SIZES = {
    "tiny": dict(backbone="small_cnn", small_cnn_channels=(8, 16), embed_dims=16, num_heads=2, ffn_dims=32,
                 dropout=0.0, queries_per_view=1, depth_bins=4, group_size=4, wm_layers=1, critic_layers=1),
    "demo": dict(backbone="small_cnn", small_cnn_channels=(16, 32, 64, 96), embed_dims=64, num_heads=4, ffn_dims=128,
                 dropout=0.0, queries_per_view=4, depth_bins=8, group_size=32),
    "paper": dict(backbone="swin_t", embed_dims=256, num_heads=8, ffn_dims=1024, dropout=0.1, queries_per_view=6,
                  depth_bins=64, group_size=32),
}


DEVICE = torch.device("cuda" if torch.cuda.is_available() else "cpu")


def sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()


def one_step(m: CoIRLModule, opts: list[torch.optim.Optimizer], batch: dict) -> None:
    parts, _, _ = m.losses(batch, step=0)
    for o in opts:
        o.zero_grad(set_to_none=True)
    sum(parts.values()).backward()
    for o in opts:
        o.step()
    sync()


def build(kind: str, size: dict, perception: str = "cameras", horizon: int = 1) -> tuple[CoIRLModule, list]:
    torch.manual_seed(0)
    m = CoIRLModule(strategy="pure_il" if kind == "law" else "decoupled", perception=perception,
                    imagination_horizon=horizon, **size).to(DEVICE)
    opts, _ = m.configure_optimizers()
    return m, opts


PRIVILEGED_PREV = ("agent_boxes", "agent_fut_boxes", "agent_fut_masks", "agent_cls", "agent_valid", "drivable_bev")


def with_prev_frame(batch: dict) -> dict:
    """``batch`` (tests/batch_factory: one frame's agents and map) with them copied as frame
    T-3's, the ``_prev`` keys privileged perception reads there (same sizes, so the same cost)."""
    return {**batch, **{f"{k}_prev": batch[k].clone() for k in PRIVILEGED_PREV}}


def step_times(size: dict, batch: dict, perceptions: list[str], steps: int) -> dict[tuple[str, str], float]:
    """Median seconds of one training step of LAW and CoIRL-AD per perception, ``{(perception,
    kind): s}``: every model built, warmed up once, then ``steps`` rounds of one step each, interleaved.
    On CPU at one intra-op thread, in CPU seconds (``time.process_time``): the step's time on an
    idle core, whatever the load of other processes; on CUDA wall seconds."""
    clock = time.perf_counter if DEVICE.type == "cuda" else time.process_time
    models = {(p, k): build(k, size, p) for p in dict.fromkeys(["cameras", *perceptions]) for k in ("law", "coirl")}
    times: dict[tuple[str, str], list[float]] = {key: [] for key in models}
    with threads(1 if DEVICE.type == "cpu" else None):
        for m, o in models.values():
            one_step(m, o, batch)  # warm-up
        for _ in range(steps):
            for key, (m, o) in models.items():
                t0 = clock()
                one_step(m, o, batch)
                times[key].append(clock() - t0)
    return {key: statistics.median(v) for key, v in times.items()}


def profile_coirl(m: CoIRLModule, batch: dict) -> dict[str, float]:
    """Wall time of the parts of one CoIRL-AD forward (no backward), seconds."""
    from coirl.rewards import compute_rewards
    from coirl.rl.sampling import step_aware_sample

    t: dict[str, float] = {}
    t0 = time.perf_counter()
    feats, hw = m.planner.encoder(batch["img"])
    m.planner.encoder(batch["img_prev"])
    t["backbone (2 frames)"] = time.perf_counter() - t0
    h_w = tuple(batch["img"].shape[-2:])
    t0 = time.perf_counter()
    outs = {}
    for n in m.actors:
        tok = m.actors[n].encode(feats, hw, batch["lidar2img"], h_w)
        outs[n] = dict(m.actors[n].plan(tok, batch["ego_fut_cmd"]), tokens=tok)
    t["actors (latent + planning)"] = time.perf_counter() - t0
    rl = outs["rl"]
    s = step_aware_sample(rl["mu"], rl["sigma"], m.hparams.group_size)
    B, K, G, n, _ = s["actions"].shape
    t0 = time.perf_counter()
    compute_rewards(s["actions"].reshape(B, K * G, n, 2), batch, m.reward_cfg)
    t["rewards"] = time.perf_counter() - t0
    state = rl["tokens"].detach()
    t0 = time.perf_counter()
    with torch.no_grad():
        nxt = m.world_model(state[:, None, None].expand(B, K, G, *state.shape[1:]), s["actions"])
    t["world-model imagination"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with torch.no_grad():
        m.reference_critic(nxt)
    m.critic(state)
    t["critic (V(s) + V_ref(s'))"] = time.perf_counter() - t0
    return t


# ------------------------------------------------------------------ demo throughput (issue 14)
REPO = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPO / "configs" / "demo.yaml"


def demo_config(path: Path = DEMO_CONFIG) -> tuple[dict, dict]:
    """(model kwargs, data section) of the config ``path`` as ``coirl fit`` composes it."""
    from coirl.lightning_cli import compose

    cfg = compose(["--config", str(path)])
    model, data = cfg["model"], cfg["data"]
    model["backbone_weights"] = None  # speed only: random weights, offline
    return model, data


# The demo's step as it stood when issue 14's throughput target was set (commit 2dfa980): the
# speed baseline "old" of the throughput table, built in the same run as today's config.
OLD_DEMO = {"crop_top": 0, "model": {"small_cnn_channels": [16, 32, 64, 96]}, "foreach": False,
            "motion": {"x_range": (-12.0, 12.0), "clip": 1.0}}


@dataclass(frozen=True)
class Setting:
    """One way of running the demo's training step. ``image`` (W, H) of the batch's views (after
    any crop); ``threads`` None: torch's default; ``model`` overrides of the model kwargs;
    ``foreach`` AdamW's multi-tensor update (None: as configured); ``motion`` GroundMotion kwargs
    (None: the module's own)."""

    name: str
    image: tuple[int, int]
    batch: int
    threads: int | None = None
    channels_last: bool = False
    compile: bool = False
    model: tuple = ()
    foreach: bool | None = None
    motion: tuple | None = None
    precision: str = "32-true"  # or "bf16-mixed": the forward under torch.autocast(bfloat16)


def demo_settings(data: dict, compile_: bool, crop_height: int = 80) -> list[Setting]:
    """The old demo step (:data:`OLD_DEMO`) and today's (configs/demo.yaml, torch's default
    threads) first, then candidates that change one thing each of today's, at the default and
    at one intra-op thread."""
    w, h = data["image_size"]
    b = data["batch_size"]
    today = (w, h - int(data.get("crop_top", 0)))
    if not 0 < crop_height <= h:
        raise ValueError(f"--crop-height {crop_height}: expected 1..{h} (the demo image height)")
    old = Setting("old (demo at 2dfa980)", (w, h - OLD_DEMO["crop_top"]), b, model=tuple(OLD_DEMO["model"].items()),
                  foreach=OLD_DEMO["foreach"], motion=tuple(OLD_DEMO["motion"].items()))
    old_1 = Setting("old, 1 thread", old.image, b, threads=1, model=old.model, foreach=old.foreach, motion=old.motion)
    out = [old, Setting("today", today, b), Setting("1 thread", today, b, threads=1), old_1]
    for threads_ in (None, 1):
        pre = "" if threads_ is None else "1 thread + "
        if today[1] != crop_height:
            out.append(Setting(f"{pre}image {w}x{crop_height}", (w, crop_height), b, threads=threads_))
        out += [
            Setting(f"{pre}channels_last", today, b, threads=threads_, channels_last=True),
            Setting(f"{pre}batch {2 * b}", today, 2 * b, threads=threads_),
        ]
    if compile_:
        out.append(Setting("1 thread + c_last + compile", today, b, threads=1, channels_last=True, compile=True))
    return out


class PartTimer:
    """CPU time (``time.process_time``, all threads of the process) of named submodules'
    forwards, summed over one step; on CUDA, wall time between synchronises.

    ``parts``: name -> list of modules; every call of a module adds to its part, or to the part
    ``route(name, args)`` names (to split one module's calls by their inputs). ``functions``:
    name -> (owner, attribute) of plain functions timed as parts too (patched until :meth:`remove`).
    """

    def __init__(self, parts: dict[str, list[torch.nn.Module]], route=None,
                 functions: dict[str, tuple[object, str]] | None = None) -> None:
        self.clock = time.perf_counter if DEVICE.type == "cuda" else time.process_time
        self.total: dict[str, float] = {k: 0.0 for k in (*parts, *(functions or {}))}
        self._start: dict[int, tuple[str, float]] = {}
        self._handles = []
        self._patched: list[tuple[object, str, object]] = []
        for name, mods in parts.items():
            for mod in mods:
                self._handles.append(mod.register_forward_pre_hook(self._pre(name, route)))
                self._handles.append(mod.register_forward_hook(self._post))
        for name, (owner, attr) in (functions or {}).items():
            self._patched.append((owner, attr, getattr(owner, attr)))
            setattr(owner, attr, self._timed(name, getattr(owner, attr)))

    def _pre(self, name: str, route):
        def hook(mod, args) -> None:
            sync()
            self._start[id(mod)] = (route(name, args) if route else name, self.clock())
        return hook

    def _post(self, mod, args, out) -> None:
        sync()
        name, t0 = self._start.pop(id(mod))
        self.total[name] = self.total.get(name, 0.0) + self.clock() - t0

    def _timed(self, name: str, fn):
        def timed(*args, **kwargs):
            sync()
            t0 = self.clock()
            try:
                return fn(*args, **kwargs)
            finally:
                sync()
                self.total[name] += self.clock() - t0
        return timed

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        for owner, attr, fn in reversed(self._patched):
            setattr(owner, attr, fn)


def model_parts(m: CoIRLModule) -> dict[str, list[torch.nn.Module]]:
    """The profile's parts: backbone (encoder), latent decoders, world model, critics."""
    actors = [*m.actors.values(), *([m.behaviour_actor] if getattr(m, "behaviour_actor", None) is not None else [])]
    critics = [c for c in (m.critic, m.reference_critic) if c is not None]
    return {"backbone": [m.planner.encoder], "latent decoders": [a.latent for a in actors], "world model": [m.world_model],
            "critics": critics}


@contextlib.contextmanager
def threads(n: int | None) -> Iterator[None]:
    """``torch.set_num_threads(n)`` inside the block (None: unchanged)."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class DemoRun:
    """A demo-config model, its optimisers and one batch, for one :class:`Setting`."""

    def __init__(self, setting: Setting, model_kw: dict, past: int) -> None:
        torch.manual_seed(0)
        self.s = setting
        self.m = CoIRLModule(**{**model_kw, **dict(setting.model)}).to(DEVICE)
        if setting.motion is not None and self.m.planner.motion is not None:
            from coirl.model.motion import GroundMotion
            self.m.planner.motion = GroundMotion(**dict(setting.motion)).to(DEVICE)
        self.opts, _ = self.m.configure_optimizers()
        if setting.foreach is not None:
            for o in self.opts:
                for g in o.param_groups:
                    g["foreach"] = setting.foreach
        w, h = setting.image
        self.batch = {k: v.to(DEVICE) if torch.is_tensor(v) else v
                      for k, v in make_batch(B=setting.batch, A=16, H=h, W=w, past=past).items()}
        if setting.channels_last:
            self.m.planner.encoder.to(memory_format=torch.channels_last)
        if setting.compile:
            self.m.planner.encoder = torch.compile(self.m.planner.encoder)
        self.clip = self.m.hparams.grad_clip

    def step(self, clock=time.perf_counter) -> dict[str, float]:
        """One training step (forward, under autocast for ``bf16-mixed``; backward, clip,
        optimiser steps): seconds of each phase by ``clock``, and ``cpu``: CPU seconds of the
        process (all its threads) over the step."""
        bf16 = self.s.precision == "bf16-mixed"
        with threads(self.s.threads):
            c0 = time.process_time()
            t0 = clock()
            with torch.autocast(DEVICE.type, dtype=torch.bfloat16, enabled=bf16):
                parts, _, _ = self.m.losses(self.batch, step=10**6)  # every loss on
                total = sum(parts.values())
            sync()
            t1 = clock()
            for o in self.opts:
                o.zero_grad(set_to_none=True)
            total.backward()
            sync()
            t2 = clock()
            if self.clip:
                torch.nn.utils.clip_grad_norm_(self.m.parameters(), self.clip)
            for o in self.opts:
                o.step()
            if self.m.behaviour_actor is not None:
                self.m.behaviour_actor.load_state_dict(self.m.actors[self.m.strategy.rl].state_dict())
            sync()
            t3 = clock()
            cpu = time.process_time() - c0
        return {"forward": t1 - t0, "backward": t2 - t1, "optimiser": t3 - t2, "step": t3 - t0, "cpu": cpu}

    def profile(self, parts: dict | None = None, route=None, functions: dict | None = None,
                rest: str = "rest of forward (RL sampling, rewards, heads, losses)") -> dict[str, float]:
        """Seconds per part of one step (:class:`PartTimer`, CPU seconds on CPU): the hooked
        modules' forwards (``parts``, default :func:`model_parts`; ``route`` and ``functions`` as
        the timer's), the rest of the forward, backward, optimiser."""
        timer = PartTimer(parts if parts is not None else model_parts(self.m), route=route, functions=functions)
        try:
            t = self.step(clock=timer.clock)
        finally:
            timer.remove()
        prof = dict(timer.total)
        prof[rest] = t["forward"] - sum(timer.total.values())
        prof["backward"] = t["backward"]
        prof["optimiser (clip, AdamW, behaviour copy)"] = t["optimiser"]
        return prof


def _load() -> float:
    """The 1-minute load average (nan where the OS has none)."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return float("nan")


def throughput(rounds: int, compile_: bool = False, crop_height: int = 80) -> dict[str, float]:
    """Samples/s of each demo setting (median over ``rounds`` interleaved steps); prints a table,
    the profile of today's and the best setting, and ``demo_speedup`` (best / today)."""
    torch.set_flush_denormal(True)
    model_kw, data = demo_config()
    past = int(data.get("num_past_frames", 0))
    settings = demo_settings(data, compile_, crop_height)
    t0 = time.perf_counter()
    runs = [DemoRun(s, model_kw, past) for s in settings]
    for r in runs:  # warm-up (and compilation)
        r.step()
        r.step()
    print(f"[demo throughput] configs/demo.yaml model, {len(runs)} settings built and warmed up in "
          f"{time.perf_counter() - t0:.0f} s; torch threads default {torch.get_num_threads()}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, {rounds} interleaved rounds on {DEVICE.type}")
    times: dict[str, list[float]] = {r.s.name: [] for r in runs}
    cpus: dict[str, list[float]] = {r.s.name: [] for r in runs}
    loads = []
    for _ in range(rounds):
        loads.append(_load())
        for r in runs:
            t = r.step()
            times[r.s.name].append(t["step"])
            cpus[r.s.name].append(t["cpu"])
    print(f"[demo throughput] 1-min load average at each round: {' '.join(f'{x:.1f}' for x in loads)} "
          f"(other processes share the cores: compare within this run only)")
    rate = {r.s.name: r.s.batch / statistics.median(times[r.s.name]) for r in runs}
    per_cpu = {r.s.name: r.s.batch / statistics.median(cpus[r.s.name]) for r in runs}
    old, base, base_cpu = rate[settings[0].name], rate[settings[1].name], per_cpu[settings[2].name]
    print(f"    {'setting':<34} {'image':>7} {'batch':>5} {'median ms':>10} {'samples/s':>10} {'x old':>6} {'x today':>8}"
          f" {'CPU ms':>8} {'samples/CPU-s':>14} {'x 1 thread':>10}")
    for r in runs:
        n = r.s.name
        print(f"    {n:<34} {r.s.image[0]:>3}x{r.s.image[1]:<3} {r.s.batch:>5} {statistics.median(times[n]) * 1e3:>10.1f} "
              f"{rate[n]:>10.2f} {rate[n] / old:>6.2f} {rate[n] / base:>8.2f} {statistics.median(cpus[n]) * 1e3:>8.1f} "
              f"{per_cpu[n]:>14.2f} {per_cpu[n] / base_cpu:>10.2f}")
    print("    (samples/CPU-s of a 1-thread setting is its rate on an idle core, whatever the load; "
          "x 1 thread compares it with today's sizes at 1 thread)")
    best = max(runs, key=lambda r: rate[r.s.name])
    best_cpu = max(runs, key=lambda r: per_cpu[r.s.name] if r.s.threads == 1 else 0.0)
    for r in dict.fromkeys([runs[0], runs[1], runs[2], best_cpu]):
        prof = r.profile()
        total = sum(prof.values())
        print(f"[demo throughput] CPU profile of one step, {r.s.name} ({total * 1e3:.1f} CPU ms, data excluded):")
        for k, v in prof.items():
            print(f"    {k:<54} {v * 1e3:8.1f} ms  {100 * v / total:5.1f}%")
    print(f"demo_samples_per_s_old: {old:.2f}")
    print(f"demo_samples_per_s_today: {base:.2f}")
    print(f"demo_speedup_today_vs_old: {base / old:.2f}")
    print(f"demo_speedup_today_vs_old_per_cpu_s_1_thread: {per_cpu[settings[2].name] / per_cpu[settings[3].name]:.2f} "
          f"(1-thread settings: CPU time, independent of the load)")
    print(f"demo_samples_per_s_best: {rate[best.s.name]:.2f} ({best.s.name})")
    print(f"demo_samples_per_cpu_s_best_1_thread: {per_cpu[best_cpu.s.name]:.2f} ({best_cpu.s.name}; "
          f"today's sizes at 1 thread: {base_cpu:.2f})")
    print(f"demo_speedup: {rate[best.s.name] / base:.2f}")
    return rate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", default=["demo", "paper"], choices=list(SIZES))
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--demo-image", default="192x112")
    ap.add_argument("--paper-image", default="320x192")
    ap.add_argument("--demo-batch", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=5, help="throughput: interleaved steps per demo setting")
    ap.add_argument("--compile", action="store_true", help="throughput: add torch.compile settings (slow to build)")
    ap.add_argument("--crop-height", type=int, default=80, help="throughput: image height of the sky-crop settings")
    ap.add_argument("--horizons", nargs="+", type=int, default=[1],
                    help="model.imagination_horizon values of CoIRL-AD timed against LAW (1 always included)")
    ap.add_argument("--no-profile", action="store_true",
                    help="skip the forward profile and the deployed-planner latency (benchmarks/planner_latency.py "
                         "measures it): at the paper's size on a CPU they take minutes")
    ap.add_argument("--perceptions", nargs="+", default=["cameras"], choices=["cameras", "privileged", "blind"],
                    help="model.perception kinds timed beside the camera path (LAW and CoIRL-AD each)")
    args = ap.parse_args()
    torch.set_flush_denormal(True)  # as CoIRLModule.setup does
    ratios = {}
    for size in args.sizes:
        w, h = map(int, (args.demo_image if size == "demo" else args.paper_image).split("x"))
        bsz = args.demo_batch if size == "demo" else 1
        batch = {k: v.to(DEVICE) if torch.is_tensor(v) else v
                 for k, v in with_prev_frame(make_batch(B=bsz, A=16, H=h, W=w)).items()}
        others = [p for p in args.perceptions if p != "cameras"]
        if others:
            med_p = step_times(SIZES[size], batch, others, args.steps)
            clock = "wall ms" if DEVICE.type == "cuda" else "CPU ms at 1 thread"
            print(f"[{size}] step time per perception ({clock}): batch {bsz}, camera images {w}x{h}, 16 agents, "
                  f"{args.steps} interleaved steps on {DEVICE.type}")
            for (perc, kind), t in med_p.items():
                print(f"    {perc:<11} {'LAW' if kind == 'law' else 'CoIRL-AD':<9} {t * 1e3:9.1f} ms  "
                      f"x cameras {med_p[('cameras', kind)] / t:6.1f}")
            for perc in others:
                for kind in ("law", "coirl"):
                    print(f"step_speedup_{perc}_{kind}_{size}: {med_p[('cameras', kind)] / med_p[(perc, kind)]:.2f}")
        law, law_opt = build("law", SIZES[size])
        coirl, coirl_opt = build("coirl", SIZES[size])
        runs = {"law": (law, law_opt), "coirl": (coirl, coirl_opt)}
        for hz in sorted(set(args.horizons) - {1}):
            runs[f"coirl_H{hz}"] = build("coirl", SIZES[size], horizon=hz)
        for m, o in runs.values():
            one_step(m, o, batch)  # warm-up
        times = {name: [] for name in runs}
        for _ in range(args.steps):
            for name, (m, o) in runs.items():
                t0 = time.perf_counter()
                one_step(m, o, batch)
                times[name].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in times.items()}
        ratios[size] = med["coirl"] / med["law"]
        print(f"[{size}] batch {bsz}, images {w}x{h}, {args.steps} interleaved steps on {DEVICE.type}")
        print(f"[{size}] LAW step {med['law'] * 1e3:.1f} ms, CoIRL-AD step {med['coirl'] * 1e3:.1f} ms, ratio {ratios[size]:.3f}")
        for name in runs:
            if name.startswith("coirl_H"):
                print(f"[{size}] CoIRL-AD imagination_horizon {name[7:]}: step {med[name] * 1e3:.1f} ms, "
                      f"ratio to LAW {med[name] / med['law']:.3f}")
        if len(runs) > 2:
            for hz in sorted(set(args.horizons) | {1}):
                key = "coirl" if hz == 1 else f"coirl_H{hz}"
                print(f"step_time_ratio_{size}_H{hz}: {med[key] / med['law']:.3f}")
        if args.no_profile:
            continue
        coirl.eval()
        law.eval()
        with torch.no_grad():
            prof = profile_coirl(coirl, batch)
            # deployed planner: one actor; interleaved, median of 10, after a warm-up of each
            law(batch)
            coirl(batch)
            ts: dict[str, list[float]] = {"law": [], "coirl": []}
            for _ in range(10):
                for name, m in (("law", law), ("coirl", coirl)):
                    t0 = time.perf_counter()
                    m(batch)
                    sync()
                    ts[name].append(time.perf_counter() - t0)
            lat = {k: statistics.median(v) for k, v in ts.items()}
        total = sum(prof.values())
        print(f"[{size}] CoIRL-AD forward profile ({total * 1e3:.1f} ms):")
        for k, v in sorted(prof.items(), key=lambda kv: -kv[1]):
            print(f"    {k:<28} {v * 1e3:8.1f} ms  {100 * v / total:5.1f}%")
        print(f"[{size}] deployed planner latency CoIRL-AD / LAW: {lat['coirl'] / lat['law']:.3f}")
    if "demo" in args.sizes:
        throughput(args.rounds, compile_=args.compile, crop_height=args.crop_height)
    for size, r in ratios.items():
        print(f"step_time_ratio_{size}: {r:.3f}")



if __name__ == "__main__":
    main()
