"""``coirl sim``: the deployed planner (or a baseline) in closed loop in the synthetic world.

    coirl sim --ckpt_path runs/demo/version_0/checkpoints/last.ckpt \\
        [--scenes val|all|scene-0004,scene-0010] [--agents log|reactive] [--out DIR] \\
        [--planner model|expert|expert_tracked|cv|mean] [--data.dataroot DIR] [--no-gif] \\
        [--command route_frame|ego_frame|log] [--start_offset LAT_M,YAW_DEG] [--n_boot 2000] \\
        [--decouple none|speed_from_log|lateral_from_log]

The views are built with the data settings the checkpoint recorded (``image_size``,
``crop_top``, ``num_past_frames``, ``normalize_mean/std``): what the planner trained on. The
world is the checkpoint's training world, or ``--data.dataroot`` (another world of the same rig:
its cameras are checked against the training world's). Without a checkpoint (the baselines)
``--data.dataroot`` names the world. Writes ``<out>/<scene>.json`` per scene,
``<out>/summary.json`` and ``<out>/<scene>.gif``; prints the table, the benchmark (means with
bootstrap intervals, failure taxonomy: :mod:`coirl.sim.benchmark`), how many commands each rule
flips against the log's (:mod:`coirl.sim.command`) and the cost per tick. ``--decouple`` (a
diagnostic) takes the plan's speed or its steering from the log (:mod:`coirl.sim.decouple`).
"""

from __future__ import annotations

import argparse
import inspect
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from coirl.atomic import atomic_write_json, jsonable
from coirl.config import UserError
from coirl.sim.benchmark import N_BOOT, annotate_failures, benchmark, format_benchmark
from coirl.sim.command import COMMAND_RULES, command_flips
from coirl.sim.decouple import DECOUPLE_MODES
from coirl.sim.loop import AGENT_MODES, FIRST_KEYFRAME, Inputs, SceneRun, run_scene
from coirl.sim.metrics import COMFORT, summarise, scene_metrics
from coirl.sim.planners import PLANNERS, Planner, cv_planner, expert_planner, mean_planner, model_planner

COLUMNS = ("NC", "DAC", "EP", "TTC", "C", "PDMS", "Col", "ColAF", "Prog_m")
METRIC_OF = {"NC": "nc", "DAC": "dac", "EP": "ep", "TTC": "ttc", "C": "comfort", "PDMS": "pdms", "Col": "collisions",
             "ColAF": "at_fault_collisions", "Prog_m": "progress_m"}


class _Parser(argparse.ArgumentParser):
    """argparse that raises :class:`UserError` (one ``coirl: error:`` line) instead of printing usage."""

    def error(self, message: str):  # noqa: D102
        raise UserError(f"coirl sim: {message}")


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = _Parser(prog="coirl sim", description="closed-loop evaluation in the synthetic world")
    ap.add_argument("--ckpt_path", default=None, help="a checkpoint written by coirl fit (needed by --planner model); "
                                                      "its data settings build the views")
    ap.add_argument("--scenes", default="val", help="a split (val, train, all) or scene names, comma separated")
    ap.add_argument("--agents", default="log", choices=AGENT_MODES)
    ap.add_argument("--planner", default="model", choices=PLANNERS)
    ap.add_argument("--out", default=None, help="output folder (default runs/sim/<planner>-<agents>)")
    ap.add_argument("--data.dataroot", dest="dataroot", default=None,
                    help="the world to drive in (default: the checkpoint's training world)")
    ap.add_argument("--data.version", dest="version", default=None)
    ap.add_argument("--gif", default=True, action=argparse.BooleanOptionalAction, help="write a GIF per scene")
    ap.add_argument("--num_threads", type=int, default=None, help="torch intra-op threads (1 on shared cores)")
    ap.add_argument("--command", default="route_frame", choices=COMMAND_RULES,
                    help="the planner's driving command: the route's geometry ahead of the ego's progress, in the "
                         "route's frame (default); the same point in the ego's own frame; or the log's (oracle)")
    ap.add_argument("--start_offset", default=None, type=_start_offset, metavar="LAT_M,YAW_DEG",
                    help="start every scene off the logged pose: metres to the left, degrees counter-clockwise")
    ap.add_argument("--n_boot", type=int, default=N_BOOT, help="bootstrap resamples of the benchmark's intervals")
    ap.add_argument("--decouple", default="none", choices=DECOUPLE_MODES,
                    help="diagnostic: the plan's path at the log's speed (speed_from_log), or the plan's speed on "
                         "the log's path (lateral_from_log); none: the plan as given (default)")
    ap.add_argument("--first_keyframe", type=int, default=FIRST_KEYFRAME, help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def _start_offset(text: str) -> tuple[float, float]:
    """``"LAT_M,YAW_DEG"`` -> (metres, radians)."""
    parts = text.replace(" ", "").split(",")
    try:
        lat, deg = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT_M,YAW_DEG (e.g. 1.0,4), got {text!r}") from None
    return lat, math.radians(deg)


def data_settings(ckpt_data: dict | None, dataroot: str | None = None, version: str | None = None) -> dict:
    """The DataModule's defaults, updated by the data settings a checkpoint recorded
    (``datamodule_hyper_parameters``), then by ``--data.dataroot`` / ``--data.version``."""
    from coirl.datamodules import NuScenesDataModule

    sig = inspect.signature(NuScenesDataModule.__init__)
    out = {k: p.default for k, p in sig.parameters.items() if k != "self"}
    out.update({k: v for k, v in (ckpt_data or {}).items() if k in out})
    if dataroot is None and not (ckpt_data or {}).get("dataroot"):
        raise UserError("coirl sim: --data.dataroot is needed (no --ckpt_path names a training world)")
    if dataroot is not None:
        out["dataroot"] = dataroot
    if version is not None:
        out["version"] = version
    return out


def _as_list(v) -> list:
    return [float(x) for x in v] if isinstance(v, (list, tuple)) else [float(v)]


def check_cameras(ckpt_data: dict, world) -> list[str]:
    """Refuse a checkpoint whose training world (when readable) has another camera setup (size,
    intrinsics, mounting) than the world it is to drive in. Returns notes (checks that could not
    be made)."""
    from coirl.sim.scenes import read_calibration

    root, version = ckpt_data.get("dataroot"), ckpt_data.get("version", world.version)
    if root is None:
        return ["the checkpoint does not name its training dataroot: its camera setup was not checked"]
    if Path(root).resolve() == world.dataroot.resolve():
        return []
    try:
        theirs = read_calibration(root, version)
    except Exception:  # noqa: BLE001 - any unreadable training world: say so, do not fail
        return [f"the checkpoint's training world {root} is not readable here: its camera setup was not checked"]
    diff = world.calib.differences(theirs)
    if diff:
        raise UserError(f"--ckpt_path was trained on {root}, whose cameras differ from {world.dataroot}'s "
                        f"({'; '.join(diff)}, this world first): the planner would see other images than it was "
                        "trained on")
    return []


def build_planner(args, module, ckpt_data: dict, data: dict, world) -> tuple[Planner, Inputs | None, str, list[str]]:
    """(planner, view inputs for image planners, a description, notes); ``module``: the
    checkpoint's (or None), ``data``: :func:`data_settings`."""
    from coirl.sim.batch import ViewSpec

    notes: list[str] = []
    if args.planner == "model":
        if module is None:
            raise UserError("--planner model needs --ckpt_path (a checkpoint written by coirl fit)")
        perception = getattr(module.planner, "perception", "cameras")
        if perception != "cameras":  # no cameras: the agents and the map (privileged) or the ego alone (blind)
            return (model_planner(module), Inputs(None, None, str(world.dataroot)),
                    f"model ({module.hparams.deploy_actor} actor, {perception}, {Path(args.ckpt_path).name})", notes)
        notes += check_cameras(ckpt_data, world)
        spec = ViewSpec(tuple(int(v) for v in data["image_size"]), int(data["crop_top"]),
                        tuple(data["normalize_mean"]), tuple(data["normalize_std"]), int(data["num_past_frames"]))
        if int(module.hparams.num_past_frames) != spec.num_past_frames:
            raise UserError(f"--ckpt_path: model.num_past_frames={module.hparams.num_past_frames} but "
                            f"data.num_past_frames={spec.num_past_frames}")
        return (model_planner(module), Inputs(spec, world.calib),
                f"model ({module.hparams.deploy_actor} actor, {Path(args.ckpt_path).name})", notes)
    if args.planner in ("expert", "expert_tracked"):
        return expert_planner(args.planner == "expert_tracked"), None, args.planner, notes
    if args.planner == "cv":
        return cv_planner(), None, "constant velocity", notes
    table = module.mean_traj_table.detach().float() if module is not None else None
    if table is None or not bool(table.abs().sum() > 0):
        from coirl.datamodules import NuScenesDataModule

        keys = set(inspect.signature(NuScenesDataModule.__init__).parameters) - {"self"}
        dm = NuScenesDataModule(**{**{k: v for k, v in data.items() if k in keys}, "image_cache": False})
        table = dm.mean_trajectory_per_command()
    return mean_planner(table), None, "mean trajectory per command", notes


def format_sim_table(per_scene: dict[str, dict], summary: dict, title: str) -> str:
    """Rows: scenes then their mean; columns: :data:`COLUMNS` (``coirl test``'s layout)."""
    head = f"{'scene':<40}" + "".join(f"{c:>9}" for c in COLUMNS)
    lines = [title, head, "-" * len(head)]
    for name, m in per_scene.items():
        lines.append(f"{name:<40}" + "".join(f"{m[METRIC_OF[c]]:>9.3f}" if c not in ("Col", "ColAF")
                                               else f"{m[METRIC_OF[c]]:>9d}" for c in COLUMNS))
    lines.append("-" * len(head))
    row = summary  # its collisions are totals over the scenes
    lines.append(f"{'mean (' + str(summary['scenes']) + ' scenes; Col, Prog_m: totals)':<40}"
                 + "".join(f"{row[METRIC_OF[c]]:>9.3f}" if c not in ("Col", "ColAF") else f"{row[METRIC_OF[c]]:>9d}"
                           for c in COLUMNS))
    lines.append(f"scenes with a collision: {summary['collision_rate'] * 100:.1f} % (at fault: "
                 f"{summary['at_fault_collision_rate'] * 100:.1f} %); progress {summary['progress_m']:.1f} m of the "
                 f"expert's {summary['expert_progress_m']:.1f} m")
    lines.append("PDMS = NC x DAC x (5 EP + 5 TTC + 2 C) / 12 per scene (docs/closed_loop.md)")
    return "\n".join(lines)


def scene_record(run: SceneRun, metrics: dict) -> dict:
    """The per-scene JSON: metrics, every tick's command and plan (the one the tracker followed,
    after ``--decouple``), the ego's 10 Hz states."""
    sl = slice(run.t0, run.t_end + 1)
    return jsonable({
        "scene": run.scene.name, "split": run.scene.split, "planner": run.planner, "agents": run.agents_mode,
        "location": run.scene.plan.location, "route": run.scene.plan.route, "events": run.scene.events,
        "metrics": metrics,
        "command": run.command, "decouple": run.decouple,
        "start_offset": {"lateral_m": run.start_offset[0], "yaw_rad": run.start_offset[1]},
        "ticks": [{"step": t, "time_s": t / 10, "cmd": cmd, "commands": c, "plan_global_lidar": pts}
                  for (t, cmd, pts), c in zip(run.plans, run.commands)],
        "ego": {"steps": list(range(run.t0, run.t_end + 1)), "fields": ["x", "y", "yaw", "v", "steer", "accel"],
                "states": np.concatenate([run.ego[sl], run.accel[sl, None]], axis=1)},
        "timing_s": run.timing, "ticks_run": run.ticks,
    }, digits=6)


def write_tensorboard(out: Path, planner: str, summary: dict, per_scene: dict[str, dict]) -> None:
    """The run's results as TensorBoard scalars in ``out``: ``sim/<planner>/<key>`` (the means
    over scenes, step 0) and ``sim/<planner>/scene_pdms`` (one step per scene, in run order)."""
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(log_dir=str(out)) as tb:
        for k, v in summary.items():
            if isinstance(v, (int, float)):
                tb.add_scalar(f"sim/{planner}/{k}", float(v), 0)
        for i, m in enumerate(per_scene.values()):
            tb.add_scalar(f"sim/{planner}/scene_pdms", float(m["pdms"]), i)


def check_args(args) -> None:
    """Refuse bad numbers before any work (one error line); apply ``--num_threads``."""
    if args.n_boot < 1:
        raise UserError(f"--n_boot must be >= 1, got {args.n_boot}")
    if args.num_threads is not None:
        if args.num_threads < 1:
            raise UserError(f"--num_threads must be >= 1, got {args.num_threads}")
        torch.set_num_threads(args.num_threads)


def renderer_for(scene, needs_images: bool, gif: bool):
    """The scene's camera renderer: all six views for a camera planner, the front one for a GIF
    alone, None when nothing is drawn."""
    if not (needs_images or gif):
        return None
    from coirl.datamodules.schema import CAMERAS
    from coirl.sim.render import scene_renderer

    return scene_renderer(scene, CAMERAS if needs_images else ("CAM_FRONT",))


def format_flips(flips: dict) -> str:
    """One line: each command rule's flips against the log's command, and the commands' counts."""
    return (f"commands against the log's at the same keyframe: route_frame flips {flips['flips']['route_frame']}, "
            f"ego_frame {flips['flips']['ego_frame']} of {flips['ticks']} ticks (left / straight / right: "
            + ", ".join(f"{r} " + "/".join(str(flips['counts'][r][n]) for n in ("left", "straight", "right"))
                        for r in ("log", "route_frame", "ego_frame")) + ")")


def run_title(args, desc: str, names: list[str], world, ticks: int, start_offset: tuple[float, float]) -> str:
    """The table's title: planner, agents, command (and decoupling, start offset when set), scenes."""
    return (f"closed loop: planner {desc}, agents {args.agents}, command {args.command}"
            + (f", decouple {args.decouple}" if args.decouple != "none" else "")
            + f", {len(names)} scene(s) of {world.dataroot} from keyframe {args.first_keyframe} "
            f"({ticks} ticks of 0.5 s)"
            + (f", start offset {start_offset[0]:g} m, {np.degrees(start_offset[1]):g} deg"
               if any(start_offset) else ""))


def sim_main(argv: list[str]) -> dict:
    """Run ``coirl sim``; returns the summary dict."""
    args = parse_args(argv)
    check_args(args)
    from coirl.sim.scenes import load_scene, open_world, select_scenes

    module, ckpt_data = None, {}
    if args.ckpt_path is not None:
        from coirl.export import load_checkpoint

        module, ckpt_data = load_checkpoint(args.ckpt_path)
        module.eval()
    data = data_settings(ckpt_data, args.dataroot, args.version)
    world = open_world(data["dataroot"], data["version"])
    names = select_scenes(world, args.scenes)
    planner, inputs, desc, notes = build_planner(args, module, ckpt_data, data, world)
    for n in notes:
        print(f"coirl sim: note: {n}", file=sys.stderr)
    out = Path(args.out or f"runs/sim/{planner.name}-{args.agents}"
               + ("" if args.decouple == "none" else f"-{args.decouple}"))
    out.mkdir(parents=True, exist_ok=True)
    per_scene: dict[str, dict] = {}
    timing = {"render": 0.0, "batch": 0.0, "planner": 0.0, "tracker": 0.0, "agents": 0.0, "setup": 0.0,
              "metrics": 0.0, "gif": 0.0}
    ticks = 0
    tick_commands: list[dict[str, int]] = []
    start_offset = args.start_offset or (0.0, 0.0)
    t_start = time.perf_counter()
    for i, name in enumerate(names):
        c0 = time.perf_counter()
        scene = load_scene(world, name)
        sr = renderer_for(scene, planner.needs_images, args.gif)
        timing["setup"] += time.perf_counter() - c0
        run = run_scene(scene, planner, args.agents, inputs, keep_front=args.gif, renderer=sr,
                        first_keyframe=args.first_keyframe, command=args.command, start_offset=start_offset,
                        decouple=args.decouple)
        c1 = time.perf_counter()
        m = scene_metrics(run)
        annotate_failures({name: m})
        tick_commands += run.commands
        c2 = time.perf_counter()
        per_scene[name] = m
        atomic_write_json(out / f"{name}.json", scene_record(run, m), indent=1)
        if args.gif:
            from coirl.sim.gif import write_gif

            write_gif(run, sr, out / f"{name}.gif")
        c3 = time.perf_counter()
        for k, v in run.timing.items():
            timing[k] += v
        timing["metrics"] += c2 - c1
        timing["gif"] += c3 - c2
        ticks += run.ticks
        print(f"coirl sim: {name} ({i + 1}/{len(names)}): PDMS {m['pdms']:.3f}, {m['collisions']} collision(s), "
              f"progress {m['ep']:.2f} ({time.perf_counter() - c0:.1f} s)", file=sys.stderr, flush=True)
    total = time.perf_counter() - t_start
    summary = summarise(per_scene)
    print(format_sim_table(per_scene, summary, run_title(args, desc, names, world, ticks, start_offset)))
    bench = benchmark([per_scene], args.n_boot)
    flips = command_flips(tick_commands)
    print(format_benchmark(bench))
    print(format_flips(flips))
    per_tick = {k: timing[k] / max(ticks, 1) for k in ("render", "batch", "planner", "tracker", "agents")}
    print("per tick: " + ", ".join(f"{k} {v * 1000:.1f} ms" for k, v in per_tick.items())
          + f"; per scene: setup {timing['setup'] / len(names):.2f} s, metrics {timing['metrics'] / len(names):.2f} s, "
          f"gif {timing['gif'] / len(names):.2f} s; total {total:.1f} s")
    doc = {"planner": planner.name, "description": desc, "agents": args.agents, "dataroot": str(world.dataroot),
           "scenes": names, "first_keyframe": args.first_keyframe, "command": args.command, "decouple": args.decouple,
           "start_offset": {"lateral_m": start_offset[0], "yaw_rad": start_offset[1]}, "summary": summary,
           "benchmark": bench, "command_flips": flips,
           "per_scene": {k: {kk: vv for kk, vv in v.items() if kk != "collision_events"} for k, v in per_scene.items()},
           "timing_per_tick_s": per_tick, "timing_total_s": total, "ticks": ticks, "comfort_bounds": COMFORT,
           "checkpoint": args.ckpt_path, "notes": notes}
    atomic_write_json(out / "summary.json", doc, indent=1, digits=6)
    write_tensorboard(out, planner.name, summary, per_scene)
    print(f"closed-loop results written to {out}/ (summary.json, one JSON{' and GIF' if args.gif else ''} per scene, "
          f"TensorBoard scalars sim/{planner.name}/*)")
    return summary
