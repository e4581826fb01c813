"""Experiment runner: train and test a plan's configs over seeds, write results JSON,
``results.md`` and PNG plots (:mod:`coirl.experiments.report`, the sections the plan declares).

    coirl experiments --plan configs/experiments/paper.yaml --out docs

The plan's fields: :mod:`coirl.experiments.plan`. Every run is ``coirl fit`` + test in this
process; its test JSON, diagnostics and competition history are read back from its log directory. ``results.json`` is rewritten after
every run, and a rerun of the plan keeps the (run, seed) results already there whose settings
match (:func:`run_spec`), so an interrupted plan continues where it stopped (``--fresh``: all).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Iterator

from coirl.atomic import atomic_write_text
from coirl.config import UserError
from coirl.experiments.plan import REPORT_KEYS, final_rows, load_plan, plan_jobs, run_spec
from coirl.experiments.plots import write_plots
from coirl.experiments.report import render_markdown


def _slug(name: str) -> str:
    """A run name as one folder name ('CoIRL-AD w/o comp' -> 'CoIRL-AD_w_o_comp')."""
    return re.sub(r"[^A-Za-z0-9.-]+", "_", name).strip("_")


def _row_configs(plan: dict, run: dict) -> list[str]:
    """The ``--config`` arguments of a row: its config, the plan's common overlays, its own overlays."""
    return [a for c in [run["config"], *plan.get("common", []), *run.get("overlays", [])] for a in ("--config", c)]


def _fit_and_test(plan: dict, run: dict, seed: int, out: Path, extra: list[str]) -> dict[str, Any]:
    from coirl.config import expand_configs
    from coirl.lightning_cli import lightning_main

    run_dir = out / "runs" / f"{_slug(run['name'])}-seed{seed}"
    test_json = run_dir / "test.json"
    args = [
        "fit", *_row_configs(plan, run),
        "--data.dataroot", plan["dataroot"], "--data.synth_preset", plan.get("preset", "bench"),
        "--seed_everything", str(seed), "--trainer.default_root_dir", str(run_dir),
        "--trainer.logger.init_args.save_dir", str(run_dir), "--trainer.logger.init_args.name", "tb",
        "--test_after_fit", "true", "--model.test_output", str(test_json), *run.get("args", []), *extra,
    ]
    commit = code_commit()  # before the run: the code it imports now
    t0 = time.time()
    cli = lightning_main(expand_configs(args))
    seconds = time.time() - t0
    log_dir = Path(cli.trainer.log_dir)
    result = {
        "name": run["name"], "seed": seed, "seconds": round(seconds, 1), "config": run["config"],
        "test": json.loads(test_json.read_text())["summary"], "test_json": str(test_json),
        "ckpt": cli.trainer.checkpoint_callback.last_model_path if cli.trainer.checkpoint_callback else "",
        "diagnostics": _read_json(log_dir / "diagnostics.json", []),
        "competition": _read_json(log_dir / "competition.json", None),
        "steps": cli.trainer.global_step,
        "val_curve": val_curves(log_dir),
        "commit": commit,
    }
    if plan.get("test_world"):
        ensure_world(plan, plan["test_world"])
        t1 = time.time()
        if plan["test_world"].get("open_loop", True):
            result["test_world"] = test_on_world(plan, run, result, run_dir, extra)
        result["sim"] = sim_on_world(plan, result["ckpt"], run_dir / "sim")
        result["eval_seconds"] = round(time.time() - t1, 1)
    return result


def _test_world_data(plan: dict) -> list[str]:
    """``coirl test`` data options of the plan's test world: a second synthetic world (the plan's
    preset with another seed, created when missing), its split ``split`` (default all scenes)."""
    tw = plan["test_world"]
    return ["--data.dataroot", tw["dataroot"], "--data.synthesize", "true", "--data.synth_preset",
            plan.get("preset", "bench"), "--data.synth_seed", str(tw.get("seed", 1)), "--data.test_split",
            tw.get("split", "all")]


def test_on_world(plan: dict, run: dict, res: dict, run_dir: Path, extra: list[str]) -> dict:
    """Open loop on the plan's test world (which choices read it is the plan's ``choices``): the
    test table's summary."""
    out = run_dir / "test_world.json"
    _test_checkpoint(plan, run, res["ckpt"], out, [*_test_world_data(plan), *_test_extra(extra)])
    return json.loads(out.read_text())["summary"]


def _test_extra(extra: list[str]) -> list[str]:
    """The plan's extra options that still apply to a test run (the trainer's test limits), so
    that the test world is scored on as many batches as the training world's test table."""
    keep, out = ("--trainer.limit_test_batches", "--trainer.fast_dev_run"), []
    for i, a in enumerate(extra[:-1]):
        if a in keep:
            out += [a, extra[i + 1]]
    return out


def _test_checkpoint(plan: dict, run: dict, ckpt: str, out_json: Path, data_args: list[str]) -> None:
    """``coirl test`` of a run's checkpoint with the row's configs and args, then ``data_args``."""
    from coirl.config import expand_configs
    from coirl.lightning_cli import lightning_main

    args = ["test", *_row_configs(plan, run), *run.get("args", []), *data_args, "--ckpt_path", ckpt,
            "--model.test_output", str(out_json), "--trainer.logger", "false",
            "--trainer.default_root_dir", str(out_json.parent)]
    lightning_main(expand_configs(args))


SCENE_KEYS = ("pdms", "nc", "dac", "ep", "ttc", "comfort", "failures", "first_failure", "route_offsets_m", "steered_back")
DEFAULT_SIM_BASELINES = ("cv", "expert")


def ensure_world(plan: dict, world: dict) -> bool:
    """Synthesise a test world (``world``: its ``dataroot`` and ``seed``, the plan's preset) when
    it is missing; True when it existed already."""
    from coirl.datamodules.synth.generate import synthesize

    if (Path(world["dataroot"]) / "synth_meta.json").is_file():
        return True
    synthesize(world["dataroot"], preset=plan.get("preset", "bench"), seed=int(world.get("seed", 1)))
    return False


def sim_on_world(plan: dict, ckpt: str | None, out: Path, planner: str = "model", args: list[str] = ()) -> dict:
    """``coirl sim`` on the plan's test world (``sim.scenes``, default its validation scenes),
    with ``args`` (a diagnostic's options) after the plan's: the summary (PDMS, NC, DAC, EP,
    TTC, comfort, collisions, at-fault collisions) and ``per_scene`` (:data:`SCENE_KEYS` of
    every scene: what the benchmark's intervals and taxonomy read)."""
    from coirl.sim.cli import sim_main

    tw, sim = plan["test_world"], plan.get("sim") or {}
    argv = ["--data.dataroot", tw["dataroot"], "--scenes", str(sim.get("scenes", "val")), "--agents",
            sim.get("agents", "log"), "--planner", planner, "--out", str(out), "--no-gif", *args]
    if ckpt:
        argv += ["--ckpt_path", ckpt]
    summary = sim_main(argv)
    per_scene = json.loads((out / "summary.json").read_text())["per_scene"]
    return {**summary, "per_scene": {name: {k: m.get(k) for k in SCENE_KEYS} for name, m in per_scene.items()}}


def sim_baselines(plan: dict, out_dir: Path, before: dict) -> dict:
    """The closed-loop baselines on the test world (``sim.baselines``, default cv and the
    replayed expert), once per plan: those already in ``before`` (an earlier results.json's
    ``test_world_baselines``) are kept."""
    names = (plan.get("sim") or {}).get("baselines", list(DEFAULT_SIM_BASELINES))
    return {name: before.get(name) or sim_on_world(plan, None, out_dir / "runs" / f"sim-{name}", name)
            for name in names}


VAL_CURVE_TAGS = {"il": "val/il/L2_avg", "rl": "val/rl/L2_avg"}


def val_curves(log_dir: Path) -> dict[str, list[list[float]]]:
    """Validation L2 avg of each actor against iterations, from the run's TensorBoard events:
    ``{"il": [[iteration, L2_avg], ...], "rl": [...]}`` (iteration = logged step + 1, the
    iterations done when that validation ran)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags().get("scalars", []))
    return {actor: [[e.step + 1, round(float(e.value), 4)] for e in acc.Scalars(tag)]
            for actor, tag in VAL_CURVE_TAGS.items() if tag in tags}


# the lab's tools are not training code: this package, its files before it was one, the plans
TRAINING_PATH = ("coirl", "callbacks", "datamodules", "configs", ":!coirl/experiments", ":!coirl/experiments.py",
                 ":!coirl/experiments_report.py", ":!coirl/rl_report.py", ":!coirl/ceilings.py", ":!configs/experiments")


def code_commit() -> str:
    """The training code that ran: the last commit that changed it (:data:`TRAINING_PATH`: the
    package, callbacks, data and configs, not this runner and its report), ``+dirty`` when it
    has uncommitted changes; ``unknown`` outside git. Commits that touch only the report, the
    docs or the tests do not change it, so the runs of a resumed plan compare."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "log", "-1", "--format=%h", "--abbrev=12", "--", *TRAINING_PATH], cwd=root,
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", *TRAINING_PATH], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return (head or "unknown") + ("+dirty" if dirty else "")


def machine() -> str:
    """The machine in a few words: CPU model, cores, torch version and intra-op threads."""
    import platform

    import torch

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU"
    return f"{model}, {os.cpu_count()} cores{gpu}, torch {torch.__version__}"


def _read_json(path: Path, default):
    return json.loads(path.read_text()) if path.is_file() else default


def _test_on_subset(plan: dict, res: dict, tokens: str, out: Path, tag: str) -> dict:
    test_json = out / "runs" / f"{_slug(res['name'])}-seed{res['seed']}" / f"test_{tag}.json"
    run = next(r for r in plan["runs"] if r["name"] == res["name"])
    _test_checkpoint(plan, run, res["ckpt"], test_json, ["--data.dataroot", plan["dataroot"], "--data.token_file", tokens])
    return json.loads(test_json.read_text())["summary"]


def _finished(out_dir: Path, key: str = "results") -> list[dict]:
    """The (run, seed) results (``key`` "diagnostics": the diagnostic runs) already in
    ``<out>/results.json`` and the shards' files (``results.shard<I>.json``, complete or partial)."""
    found: list[dict] = []
    for path in [out_dir / "results.json", *sorted(out_dir.glob("results.shard*.json"))]:
        if not path.is_file():
            continue
        try:
            found += list(json.loads(path.read_text()).get(key) or [])
        except (json.JSONDecodeError, AttributeError) as err:
            raise UserError(f"{path}: not a results file of coirl experiments ({err}); move it away or pass --fresh")
    return found


def _unnamed(spec: dict | None) -> str:
    """A run spec without the row's name, as a comparable key (another plan may call the row otherwise)."""
    spec = dict(spec or {})
    spec["run"] = {k: v for k, v in (spec.get("run") or {}).items() if k != "name"}
    return json.dumps(spec, sort_keys=True)


def _reusable(plan: dict) -> dict[str, list[dict]]:
    """The finished results of every plan the ``reuse`` entries name, by folder."""
    return {e["from"]: _finished(Path(e["from"])) for e in plan.get("reuse") or []}


def reused(plan: dict, run: dict, seed: int, spec: dict, finished: dict[str, list[dict]] | None = None) -> dict | None:
    """The (run, seed) another plan finished with this spec (the plan's ``reuse``: ``{from: that
    plan's --out, rows: {this row: that row}}``), renamed to this row and marked ``reused_from``
    (that folder, row and the commit it trained with); None when that plan has no such seed.
    UserError when that plan's row was trained with another spec: reusing it would report a
    configuration this plan does not name. ``finished``: each ``from`` folder's results, read
    once by the caller (:func:`_reusable`); read here when None."""
    finished = finished if finished is not None else _reusable(plan)
    for entry in plan.get("reuse") or []:
        old = entry["rows"].get(run["name"])
        if old is None:
            continue
        for r in finished[entry["from"]]:
            if r.get("name") != old or r.get("seed") != seed:
                continue
            if _unnamed(r.get("spec")) != _unnamed(spec):
                raise UserError(f"reuse: {entry['from']}: row {old!r} seed {seed} was trained with another spec than "
                                f"this plan's row {run['name']!r} ({r.get('spec')} against {spec}): drop it from reuse.rows")
            return {**r, "name": run["name"], "spec": spec,
                    "reused_from": {"from": entry["from"], "name": old, "commit": r.get("commit")}}
    return None


def run_diagnostics(plan: dict, out_dir: Path, extra: list[str], fresh: bool, shard: tuple[int, int] | None,
                    save) -> list[dict]:
    """The plan's diagnostic runs (``ladder.diagnostics``: :func:`coirl.experiments.ladder_report.diagnostic_jobs`):
    ``coirl sim`` of a finished row's checkpoint with the variant's options. Kept when a run with the
    same spec (the row's run spec, the seed, the variant) is already there; with ``shard`` (I, N)
    only the jobs ``j % N == I`` whose row has finished (in any shard's file). ``save(diags)`` is
    called after each run."""
    from coirl.experiments.ladder_report import diagnostic_jobs

    jobs = diagnostic_jobs(plan)
    if not jobs:
        return []
    done = {json.dumps(d["spec"], sort_keys=True): d for d in ([] if fresh else _finished(out_dir, "diagnostics"))}
    rows = {(r["name"], r["seed"]): r for r in _finished(out_dir)}
    runs = {r["name"]: r for r in plan["runs"]}
    diags: list[dict] = []
    for j, (name, seed, variant) in enumerate(jobs):
        spec = {"row": run_spec(plan, runs[name], seed, extra), "variant": variant}
        key = json.dumps(spec, sort_keys=True)
        res = rows.get((name, seed))
        if key in done:
            diags.append(done[key])
            continue
        if (shard and j % shard[1] != shard[0]) or res is None or json.dumps(res.get("spec"), sort_keys=True) != \
                json.dumps(spec["row"], sort_keys=True):
            continue  # another shard's job, or its row has not finished (with this spec)
        out = out_dir / "runs" / f"{_slug(name)}-seed{seed}" / f"sim-{_slug(variant['name'])}"
        t0 = time.time()
        sim = sim_on_world(plan, res["ckpt"], out, "model", [str(a) for a in variant.get("args") or []])
        diags.append({"row": name, "seed": seed, "variant": variant, "spec": spec, "sim": sim,
                      "seconds": round(time.time() - t0, 1), "commit": code_commit()})
        save(diags)
    return diags


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"I/N"`` -> (I, N) with 0 <= I < N; None for None."""
    if text is None:
        return None
    m = re.fullmatch(r"(\d+)/(\d+)", text)
    if not m or not int(m.group(1)) < int(m.group(2)):
        raise UserError(f"--shard {text!r}: expected I/N with 0 <= I < N, e.g. 0/2")
    return int(m.group(1)), int(m.group(2))


def _longtail_rows(plan: dict, results: list[dict], out_dir: Path) -> list[dict]:
    """The plan's ``longtail`` rows: each seed's baseline and model tested again on the keyframes
    where their L2 (or collisions) is worst (:func:`coirl.datamodules.build_longtail`)."""
    from coirl.datamodules import build_longtail

    rows: list[dict] = []
    lt = plan.get("longtail")
    for seed in plan["seeds"] if lt else []:
        pair = [r for r in results if r["seed"] == seed and r["name"] in (lt["baseline"], lt["model"])]
        for kind in ("l2", "collision"):
            tokens = out_dir / "runs" / f"longtail_{kind}-seed{seed}.txt"
            toks = build_longtail([r["test_json"] for r in pair], kind, str(tokens))
            for r in pair:
                row = {"name": f"{r['name']} (long-tail {kind})", "seed": seed, "n_tokens": len(toks)}
                row["test"] = _test_on_subset(plan, r, str(tokens), out_dir, f"longtail_{kind}") if toks else {}
                rows.append(row)
    return rows


def run_plan(plan_path: str, out: str, extra: list[str] | None = None, fresh: bool = False,
             shard: tuple[int, int] | None = None) -> dict[str, Any]:
    """Run every (run, seed) of the plan; returns and writes ``<out>/results.json`` and ``results.md``.

    Resumable: ``results.json`` is rewritten (atomically, ``"complete": false``) after every
    (run, seed), and a (run, seed) whose :func:`run_spec` matches a result already there is
    skipped, so an interrupted plan continues where it stopped (``fresh``: run everything).
    ``shard = (I, N)``: run only the jobs ``j`` (:func:`plan_jobs` order) with ``j % N == I`` and write
    them to ``results.shard<I>.json``; N processes (one thread each) share the cores, and a
    final run without ``shard`` collects every shard's results and writes the document.
    A final world already driven (``--final``: ``final``, ``final_world_baselines``) stays on
    record; rows added since carry no ``final_sim``.
    """
    plan = load_plan(plan_path)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    extra = list(extra or [])
    t0 = time.time()
    before = {} if fresh else _read_json(out_dir / "results.json", {})  # read now: partial writes replace it
    done = {json.dumps(r.get("spec"), sort_keys=True): r for r in ([] if fresh else _finished(out_dir))}
    results: list[dict] = []
    others = _reusable(plan)  # read once, not per (run, seed)
    target = out_dir / (f"results.shard{shard[0]}.json" if shard else "results.json")
    jobs = plan_jobs(plan)
    for j, (seed, run) in enumerate(jobs):
        spec = run_spec(plan, run, seed, extra)
        key = json.dumps(spec, sort_keys=True)
        if key in done:
            print(f"coirl experiments: {run['name']} seed {seed}: finished earlier, kept", flush=True)
            results.append(done[key])
            continue
        old = reused(plan, run, seed, spec, others)
        if old is not None:
            print(f"coirl experiments: {run['name']} seed {seed}: reused from {old['reused_from']['from']}", flush=True)
            results.append(old)
            continue
        if shard and j % shard[1] != shard[0]:
            continue  # another shard's job
        res = _fit_and_test(plan, run, seed, out_dir, extra)
        res["spec"] = spec
        results.append(res)
        partial = {"plan": plan, "plan_file": plan_path, "complete": False, "results": results}
        atomic_write_text(str(target), json.dumps(partial, indent=1))

    def save_diagnostics(diags: list[dict]) -> None:
        partial = {"plan": plan, "plan_file": plan_path, "complete": False, "results": results, "diagnostics": diags}
        atomic_write_text(str(target), json.dumps(partial, indent=1))

    diagnostics = run_diagnostics(plan, out_dir, extra, fresh, shard, save_diagnostics)
    if shard:
        return {"plan": plan, "results": results, "complete": False, "diagnostics": diagnostics}
    longtail_rows = _longtail_rows(plan, results, out_dir)
    baselines = {}
    if plan.get("test_world"):  # the closed-loop baselines on the test world, once per plan
        baselines = sim_baselines(plan, out_dir, before.get("test_world_baselines") or {})
    doc = {
        "plan": plan, "plan_file": plan_path, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "command": "coirl experiments " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["experiments"] else
        f"coirl experiments --plan {plan_path} --out {out}", "seconds": round(time.time() - t0, 1),
        "run_seconds": round(sum(r.get("seconds", 0.0) for r in results), 1), "complete": True,
        "results": results, "longtail": longtail_rows, "machine": machine(), "commit": code_commit(),
        "test_world_baselines": baselines, "diagnostics": diagnostics,
        # a final world already driven (--final) stays on record: rows added since carry no final_sim
        **{k: before[k] for k in ("final", "final_world_baselines") if k in before},
    }
    atomic_write_text(str(out_dir / "results.json"), json.dumps(doc, indent=1))
    plots = write_plots(results, out_dir)
    atomic_write_text(str(out_dir / "results.md"), render_markdown(doc, plots))
    return doc


@contextlib.contextmanager
def _lock(path: Path) -> Iterator[None]:
    """An exclusive advisory lock on ``path`` (created) for the block: processes take turns."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _final_key(r: dict) -> str:
    return f"{r['name']}|{r['seed']}"


def run_final(plan_path: str, out: str, shard: tuple[int, int] | None = None) -> dict[str, Any]:
    """``--final``: the plan's finished checkpoints of ``final_world.rows`` (default every run) and
    its sim baselines once on the final world (``final_world``), generated now if missing, after
    every run and choice of the plan.

    Refused while any (run, seed) of the plan has not finished (a final world read before the
    choices are made would be another development world). Writes each result's ``final_sim``,
    ``final_world_baselines`` and ``final`` (when, which world, whether it existed before this
    call, the training code) into ``<out>/results.json`` and re-renders the document.
    ``shard = (I, N)``: drive only every N-th checkpoint from the I-th, into
    ``final.shard<I>.json``; a last call without ``shard`` collects them, drives what is left and
    the baselines, and writes the document."""
    plan = load_plan(plan_path)
    fw = plan.get("final_world")
    if not fw:
        raise UserError(f"{plan_path}: --final needs a final_world (dataroot and seed) in the plan")
    out_dir = Path(out)
    path = out_dir / "results.json"
    doc = json.loads(path.read_text()) if path.is_file() else {}
    have = {(r["name"], r["seed"]) for r in doc.get("results", [])}
    missing = [(run["name"], seed) for seed, run in plan_jobs(plan) if (run["name"], seed) not in have]
    if not doc.get("complete") or missing:
        raise UserError(f"{path}: --final runs only after every run of the plan has finished; missing {missing[:5]}"
                        + (" (the document is partial: run the plan without --shard first)" if not doc.get("complete") else ""))
    with _lock(out_dir / "final.lock"):  # shards started together: one generates the world, the others wait
        existed = ensure_world(plan, fw)
    record = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "dataroot": fw["dataroot"],
              "seed": fw.get("seed"), "existed_before": existed, "commit": code_commit(), "machine": machine(),
              "rows": final_rows(plan), "plan_rows": [r["name"] for r in plan["runs"]]}
    final_plan = {**plan, "test_world": fw}
    records = [record]
    for part in sorted(out_dir.glob("final.shard*.json")):  # what shards drove, and when they began
        got = json.loads(part.read_text())
        records.append(got["final"])
        for r in doc["results"]:
            if not r.get("final_sim") and _final_key(r) in got["sims"]:
                r["final_sim"] = got["sims"][_final_key(r)]
    # the first call's record: the world existed before it unless one of the calls generated it
    doc["final"] = doc.get("final") or {**min(records, key=lambda x: x["date"]),
                                        "existed_before": all(x["existed_before"] for x in records)}
    rows = set(final_rows(plan))
    jobs = [r for r in doc["results"] if r["name"] in rows]  # a shard's share: fixed, whatever has finished
    target = out_dir / f"final.shard{shard[0]}.json" if shard else path
    mine = _read_json(target, {"final": record, "sims": {}}) if shard else None
    for j, r in enumerate(jobs):
        if r.get("final_sim") or (shard and (j % shard[1] != shard[0] or _final_key(r) in mine["sims"])):
            continue
        sim = sim_on_world(final_plan, r["ckpt"], out_dir / "runs" / f"{_slug(r['name'])}-seed{r['seed']}" / "sim-final")
        if shard:
            mine["sims"][_final_key(r)] = sim
            atomic_write_text(str(target), json.dumps(mine))
        else:
            r["final_sim"] = sim
            atomic_write_text(str(path), json.dumps(doc, indent=1))
    if shard:
        return doc
    before = doc.get("final_world_baselines") or {}
    doc["final_world_baselines"] = sim_baselines(final_plan, out_dir / "final", before)
    atomic_write_text(str(path), json.dumps(doc, indent=1))
    render(out)
    return doc


def render(out: str) -> None:
    """Re-render ``<out>/results.md`` and the plots from ``<out>/results.json`` (no training),
    taking what the document says (:data:`coirl.experiments.plan.REPORT_KEYS`: its sections, comparisons,
    choices, caveats and notes) from the plan file as it is now."""
    out_dir = Path(out)
    doc = json.loads((out_dir / "results.json").read_text())
    if not doc.get("complete", True):  # an interrupted plan: render what has finished
        n_runs = len(plan_jobs(doc["plan"]))
        doc.setdefault("command", f"coirl experiments --plan {doc['plan_file']} --out {out} (partial: "
                       f"{len(doc['results'])} of {n_runs} runs finished)")
        doc.setdefault("date", time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(max(
            (out_dir / "results.json").stat().st_mtime, 0))))
        doc.setdefault("seconds", sum(r.get("seconds", 0.0) for r in doc["results"]))
        doc.setdefault("run_seconds", doc["seconds"])
        doc.setdefault("longtail", [])
        doc.setdefault("machine", machine() + " (read when rendering)")
    if Path(doc["plan_file"]).is_file():  # the hand-written parts of the plan as they are now
        current = load_plan(doc["plan_file"])
        for key in REPORT_KEYS:
            doc["plan"][key] = current.get(key)
        doc["plan"].pop("rl_report", None)  # the old form of sections and comparisons
    plots = write_plots(doc["results"], out_dir)
    atomic_write_text(str(out_dir / "results.md"), render_markdown(doc, plots))


def experiments_main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="coirl experiments")
    ap.add_argument("--plan", help="the plan to run (YAML)")
    ap.add_argument("--out", default="docs")
    ap.add_argument("--render-only", action="store_true", help="re-render results.md from <out>/results.json")
    ap.add_argument("--fresh", action="store_true", help="run every (run, seed), ignoring results already in <out>")
    ap.add_argument("--shard", default=None, help="I/N: run every N-th job from the I-th (N processes share the "
                                                  "cores); a last run without --shard writes the document")
    ap.add_argument("--final", action="store_true", help="once every run has finished: drive every checkpoint "
                    "and the sim baselines on the plan's final_world (generated then)")
    ap.add_argument("extra", nargs="*", help="extra coirl fit arguments for every run (after --)")
    args = ap.parse_args(argv)
    if args.final:
        if not args.plan:
            ap.error("--final needs --plan")
        run_final(args.plan, args.out, parse_shard(args.shard))
        if args.shard:
            print(f"final world, shard {args.shard}: {Path(args.out) / ('final.shard' + args.shard.split('/')[0] + '.json')}")
            return
        print(f"final world: results in {Path(args.out) / 'results.md'}")
        return
    if args.render_only:
        render(args.out)
        print(f"re-rendered {Path(args.out) / 'results.md'}")
        return
    if not args.plan:
        ap.error("--plan is required (or --render-only)")
    doc = run_plan(args.plan, args.out, args.extra, fresh=args.fresh, shard=parse_shard(args.shard))
    where = f"results.shard{args.shard.split('/')[0]}.json" if args.shard else "results.md"
    print(f"{len(doc['results'])} runs; results in {Path(args.out) / where}")
