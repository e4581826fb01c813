"""Experiment runner: train and test a list of configs over seeds, write results JSON,
``results.md`` (the paper's table format, mean +- spread over seeds) and PNG plots
(accumulated wins and score gap, V(s'_hat) with and without competition, IL-RL gap).

    coirl experiments --plan configs/experiments/paper.yaml --out docs

A plan (YAML)::

    dataroot: data/synth-demo         # created with the preset below if missing
    preset: demo
    seeds: [0, 1]
    common: [configs/experiments/demo_cpu.yaml]       # overlays applied to every run
    runs:
      - {name: LAW, config: configs/law.yaml}
      - {name: CoIRL-AD, config: configs/coirl.yaml}
    longtail: {baseline: LAW, model: CoIRL-AD}      # optional: long-tail L2 / collision rows

Every run is ``coirl fit`` + test in this process; its test JSON, diagnostics and
competition history are read back from its log directory. ``results.json`` is rewritten after
every run, and a rerun of the plan keeps the (run, seed) results already there whose settings
match (:func:`run_spec`), so an interrupted plan continues where it stopped (``--fresh``: all).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from coirl.report import COLUMNS, atomic_write_text

ACTOR_LABEL = {"il": "IL actor", "rl": "RL actor"}


def load_plan(path: str) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"experiment plan not found: {path}")
    plan = yaml.safe_load(p.read_text()) or {}
    for key in ("dataroot", "seeds", "runs"):
        if key not in plan:
            raise ValueError(f"{path}: missing field {key!r}")
    names = [r.get("name") for r in plan["runs"]]
    if len(set(names)) != len(names) or None in names:
        raise ValueError(f"{path}: every run needs a unique 'name'")
    return plan


def _slug(name: str) -> str:
    """A run name as one folder name ('CoIRL-AD w/o comp' -> 'CoIRL-AD_w_o_comp')."""
    return re.sub(r"[^A-Za-z0-9.-]+", "_", name).strip("_")


def _fit_and_test(plan: dict, run: dict, seed: int, out: Path, extra: list[str]) -> dict[str, Any]:
    from coirl.cli import run as coirl_main

    run_dir = out / "runs" / f"{_slug(run['name'])}-seed{seed}"
    test_json = run_dir / "test.json"
    args = ["fit", "--config", run["config"]]
    for c in plan.get("common", []):
        args += ["--config", c]
    for c in run.get("overlays", []):
        args += ["--config", c]
    args += [
        "--data.dataroot", plan["dataroot"], "--data.synth_preset", plan.get("preset", "bench"),
        "--seed_everything", str(seed), "--trainer.default_root_dir", str(run_dir),
        "--trainer.logger.init_args.save_dir", str(run_dir), "--trainer.logger.init_args.name", "tb",
        "--test_after_fit", "true", "--model.test_output", str(test_json), *run.get("args", []), *extra,
    ]
    t0 = time.time()
    cli = coirl_main(args)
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
        "commit": code_commit(),
    }
    return result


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


def code_commit() -> str:
    """``git describe``-like id of the code that ran: the commit, ``+dirty`` when the training
    code (coirl/, callbacks/, datamodules/, configs/; not this report code) differs from it; ``unknown`` outside git."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "coirl", "callbacks", "datamodules", "configs",
                                ":!coirl/experiments.py", ":!configs/experiments"],
                               cwd=root, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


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
    from coirl.cli import run as coirl_main

    test_json = out / "runs" / f"{_slug(res['name'])}-seed{res['seed']}" / f"test_{tag}.json"
    args = ["test", "--config", res["config"]]
    for c in plan.get("common", []):
        args += ["--config", c]
    args += ["--data.dataroot", plan["dataroot"], "--data.token_file", tokens, "--ckpt_path", res["ckpt"],
             "--model.test_output", str(test_json), "--trainer.logger", "false",
             "--trainer.default_root_dir", str(test_json.parent)]
    coirl_main(args)
    return json.loads(test_json.read_text())["summary"]


def run_spec(plan: dict, run: dict, seed: int, extra: list[str]) -> dict[str, Any]:
    """What decides a (run, seed)'s result: a finished run with the same spec is not run again."""
    keys = ("name", "config", "overlays", "args")
    return {"run": {k: run.get(k) for k in keys}, "seed": seed, "dataroot": plan["dataroot"],
            "preset": plan.get("preset", "bench"), "common": list(plan.get("common", [])), "extra": list(extra)}


def _finished(out_dir: Path) -> list[dict]:
    """The (run, seed) results already in ``<out>/results.json`` (complete or partial)."""
    path = out_dir / "results.json"
    if not path.is_file():
        return []
    try:
        return list(json.loads(path.read_text()).get("results", []))
    except (json.JSONDecodeError, AttributeError) as err:
        raise ValueError(f"{path}: not a results file of coirl experiments ({err}); move it away or pass --fresh")


def run_plan(plan_path: str, out: str, extra: list[str] | None = None, fresh: bool = False) -> dict[str, Any]:
    """Run every (run, seed) of the plan; returns and writes ``<out>/results.json`` and ``results.md``.

    Resumable: ``results.json`` is rewritten (atomically, ``"complete": false``) after every
    (run, seed), and a (run, seed) whose :func:`run_spec` matches a result already there is
    skipped, so an interrupted plan continues where it stopped (``fresh``: run everything).
    """
    from coirl.datamodules import build_longtail

    plan = load_plan(plan_path)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    extra = list(extra or [])
    t0 = time.time()
    done = {json.dumps(r.get("spec"), sort_keys=True): r for r in ([] if fresh else _finished(out_dir))}
    results: list[dict] = []
    for seed in plan["seeds"]:
        for run in plan["runs"]:
            spec = run_spec(plan, run, seed, extra)
            key = json.dumps(spec, sort_keys=True)
            if key in done:
                print(f"coirl experiments: {run['name']} seed {seed}: finished earlier, kept", flush=True)
                results.append(done[key])
                continue
            res = _fit_and_test(plan, run, seed, out_dir, extra)
            res["spec"] = spec
            results.append(res)
            partial = {"plan": plan, "plan_file": plan_path, "complete": False, "results": results}
            atomic_write_text(str(out_dir / "results.json"), json.dumps(partial, indent=1))
    longtail_rows: list[dict] = []
    lt = plan.get("longtail")
    if lt:
        for seed in plan["seeds"]:
            pair = [r for r in results if r["seed"] == seed and r["name"] in (lt["baseline"], lt["model"])]
            for kind in ("l2", "collision"):
                tokens = out_dir / "runs" / f"longtail_{kind}-seed{seed}.txt"
                toks = build_longtail([r["test_json"] for r in pair], kind, str(tokens))
                for r in pair:
                    row = {"name": f"{r['name']} (long-tail {kind})", "seed": seed, "n_tokens": len(toks)}
                    row["test"] = _test_on_subset(plan, r, str(tokens), out_dir, f"longtail_{kind}") if toks else {}
                    longtail_rows.append(row)
    doc = {
        "plan": plan, "plan_file": plan_path, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "command": "coirl experiments " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["experiments"] else
        f"coirl experiments --plan {plan_path} --out {out}", "seconds": round(time.time() - t0, 1),
        "run_seconds": round(sum(r.get("seconds", 0.0) for r in results), 1), "complete": True,
        "results": results, "longtail": longtail_rows, "machine": machine(), "commit": code_commit(),
    }
    atomic_write_text(str(out_dir / "results.json"), json.dumps(doc, indent=1))
    plots = write_plots(results, out_dir)
    atomic_write_text(str(out_dir / "results.md"), render_markdown(doc, plots))
    return doc


# ------------------------------------------------------------------------ report
def _agg(values: list[float]) -> str:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return f"{vals[0]:.3f}"
    return f"{statistics.mean(vals):.3f} ± {statistics.stdev(vals):.3f}"


def _table(rows: list[dict]) -> list[str]:
    """Paper-format rows (L2 1s/2s/3s/avg, Col 1s/2s/3s/avg, L2xCol), mean ± std over seeds."""
    head = "| planner | " + " | ".join(COLUMNS) + " | seeds |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        for actor, summary in r["test"].items():
            groups.setdefault((r["name"], actor), []).append(summary)
    for (name, actor), summaries in groups.items():
        label = f"{name}: {ACTOR_LABEL.get(actor, 'baseline ' + actor)}"
        cells = [_agg([s.get(c, float("nan")) for s in summaries]) for c in COLUMNS]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {len(summaries)} |")
    return lines


def write_plots(results: list[dict], out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: list[str] = []
    comp = [r for r in results if r.get("competition")]
    if comp:
        fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
        for r in comp:
            h = r["competition"]["history"]
            steps = [x["step"] for x in h]
            wins_il = [sum(1 for y in h[: i + 1] if y["winner"] == "il") for i in range(len(h))]
            wins_rl = [sum(1 for y in h[: i + 1] if y["winner"] == "rl") for i in range(len(h))]
            axes[0].plot(steps, wins_il, label=f"{r['name']} s{r['seed']} IL")
            axes[0].plot(steps, wins_rl, "--", label=f"{r['name']} s{r['seed']} RL")
            axes[1].plot(steps, [x["score_il"] - x["score_rl"] for x in h], label=f"{r['name']} s{r['seed']}")
        axes[0].set_ylabel("accumulated wins")
        axes[1].set_ylabel("score IL - RL")
        axes[1].set_xlabel("iteration")
        axes[0].legend(fontsize=6)
        fig.tight_layout()
        files.append(_save(fig, out_dir, "competition_wins.png"))
    for key, fname, ylabel in (("v_ref_next", "critic_imagined_value.png", "mean V_ref(s'_hat)"),
                               ("il_rl_gap", "il_rl_gap.png", "L2 gap IL vs RL mean trajectory (m)")):
        series = [r for r in results if any(key in d for d in r["diagnostics"])]
        if not series:
            continue
        fig, ax = plt.subplots(figsize=(6, 3.2))
        for r in series:
            pts = [(d["step"], d[key]) for d in r["diagnostics"] if key in d]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=f"{r['name']} s{r['seed']}")
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=6)
        fig.tight_layout()
        files.append(_save(fig, out_dir, fname))
    return files


def _save(fig, out_dir: Path, name: str) -> str:
    tmp = out_dir / f".tmp-{name}"
    fig.savefig(tmp, dpi=90, format="png")
    os.replace(tmp, out_dir / name)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return name


def findings(results: list[dict]) -> list[str]:
    """Plain comparisons of seed means: each run's deployed IL actor against LAW (same setting)."""
    def mean(name: str, actor: str, key: str) -> float | None:
        vals = [r["test"][actor][key] for r in results if r["name"] == name and actor in r["test"]]
        return statistics.mean(vals) if vals else None

    out = []
    for base, others in (("LAW", [n for n in dict.fromkeys(r["name"] for r in results) if "cross" not in n.lower()]),
                         ("LAW cross-city", [n for n in dict.fromkeys(r["name"] for r in results) if "cross" in n.lower()])):
        for name in others:
            if name == base or mean(base, "il", "L2_avg") is None:
                continue
            for actor in ("il", "rl"):
                l2, col = mean(name, actor, "L2_avg"), mean(name, actor, "Col_avg")
                if l2 is None:
                    continue
                bl2, bcol = mean(base, "il", "L2_avg"), mean(base, "il", "Col_avg")
                out.append(f"- {name} {ACTOR_LABEL[actor]} vs {base}: L2 avg {l2:.3f} vs {bl2:.3f} m "
                           f"({'better' if l2 < bl2 else 'worse'}), Col avg {col:.3f} vs {bcol:.3f} % "
                           f"({'better' if col < bcol else 'worse' if col > bcol else 'equal'})")
    return out or ["- (no LAW baseline in this plan)"]


def render_markdown(doc: dict, plots: list[str]) -> str:
    plan = doc["plan"]
    lines = [
        "# Results on the synthetic world",
        "",
        f"Produced by `{doc['command']}` on {doc['date']} in {doc.get('run_seconds', doc['seconds']) / 60:.1f} min "
        "of training and testing "
        f"(plan `{doc['plan_file']}`: dataroot `{plan['dataroot']}`, preset `{plan.get('preset', 'bench')}`, "
        f"seeds {plan['seeds']}, overlays {plan.get('common', [])}).",
        "",
        "L2 in metres, collision in percent (ST-P3 raster protocol, averaged over 1..2k steps); "
        "mean ± standard deviation over seeds. Baseline rows: constant velocity and per-command mean trajectory.",
        "",
    ]
    for r in doc["results"]:
        if "note" in r:
            lines.append(f"- {r['name']}: {r['note']}")
    lines += ["## Planners", "", *_table(doc["results"]), ""]
    lines += ["## Findings", "", *findings(doc["results"]), ""]
    if plan.get("notes"):
        lines += ["## Notes", "", str(plan["notes"]).strip(), ""]
    if doc["longtail"]:
        lines += ["## Long-tail subsets", "", *_table([r for r in doc["longtail"] if r["test"]]), ""]
        for r in doc["longtail"]:
            lines.append(f"- {r['name']}, seed {r['seed']}: {r['n_tokens']} samples in the subset")
        lines.append("")
    lines += ["## Training", "", "| run | seed | steps | minutes |", "|---|---|---|---|"]
    for r in doc["results"]:
        lines.append(f"| {r['name']} | {r['seed']} | {r['steps']} | {r['seconds'] / 60:.1f} |")
    lines.append("")
    for p in plots:
        lines += [f"![{p}]({p})", ""]
    return "\n".join(lines)


def render(out: str) -> None:
    """Re-render ``<out>/results.md`` and the plots from ``<out>/results.json`` (no training),
    taking the notes from the plan file as it is now."""
    out_dir = Path(out)
    doc = json.loads((out_dir / "results.json").read_text())
    if Path(doc["plan_file"]).is_file():
        doc["plan"]["notes"] = load_plan(doc["plan_file"]).get("notes")
    plots = write_plots(doc["results"], out_dir)
    atomic_write_text(str(out_dir / "results.md"), render_markdown(doc, plots))


def experiments_main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="coirl experiments")
    ap.add_argument("--plan", help="the plan to run (YAML)")
    ap.add_argument("--out", default="docs")
    ap.add_argument("--render-only", action="store_true", help="re-render results.md from <out>/results.json")
    ap.add_argument("--fresh", action="store_true", help="run every (run, seed), ignoring results already in <out>")
    ap.add_argument("extra", nargs="*", help="extra coirl fit arguments for every run (after --)")
    args = ap.parse_args(argv)
    if args.render_only:
        render(args.out)
        print(f"re-rendered {Path(args.out) / 'results.md'}")
        return
    if not args.plan:
        ap.error("--plan is required (or --render-only)")
    doc = run_plan(args.plan, args.out, args.extra, fresh=args.fresh)
    print(f"{len(doc['results'])} runs; results in {Path(args.out) / 'results.md'}")
