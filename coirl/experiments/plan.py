"""An experiment plan (YAML): what to run, and what its document says.

What decides the results (a change reruns the rows it touches, :func:`run_spec`)::

    dataroot: data/synth-demo         # created with the preset below if missing
    preset: demo
    seeds: [0, 1]
    common: [configs/experiments/demo_cpu.yaml]       # overlays applied to every run
    runs:
      - {name: LAW, config: configs/law.yaml}
      - {name: CoIRL-AD, config: configs/coirl.yaml, args: [--model.beta, "0.01"], seeds: [0]}
    longtail: {baseline: LAW, model: CoIRL-AD}      # optional: long-tail L2 / collision rows
    test_world: {dataroot: data/synth-demo-test, seed: 1, split: all}   # optional: a second world
    sim: {scenes: val, agents: log}                  # coirl sim on the test world

What the document says (:data:`REPORT_KEYS`, re-read from the plan file when re-rendering):
``sections`` (:mod:`coirl.experiments.report`), ``claims``, ``ablations``, ``baselines``,
``goal``, ``controls``, ``mechanisms`` (:mod:`coirl.experiments.rl_report`), ``choices``
(:mod:`coirl.experiments.choices`), ``caveats``, ``notes`` and ``alpha``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from coirl.config import UserError
from coirl.experiments.choices import validate as validate_choices
from coirl.experiments.report import validate as validate_sections
from coirl.experiments.rl_report import validate as validate_rl

REPORT_KEYS = ("sections", "claims", "ablations", "baselines", "goal", "controls", "mechanisms", "choices", "caveats",
               "notes", "alpha")


def load_plan(path: str) -> dict[str, Any]:
    """The plan at ``path``, checked: UserError naming the file and the field otherwise."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"experiment plan not found: {path}")
    plan = yaml.safe_load(p.read_text()) or {}
    for key in ("dataroot", "seeds", "runs"):
        if key not in plan:
            raise UserError(f"{path}: missing field {key!r}")
    if "rl_report" in plan:
        raise UserError(f"{path}: rl_report: replaced by the plan's own `sections`, `goal`, `controls` and `mechanisms` "
                        "(coirl/experiments/rl_report.py's docstring)")
    names = [r.get("name") for r in plan["runs"]]
    if len(set(names)) != len(names) or None in names:
        raise UserError(f"{path}: every run needs a unique 'name'")
    for r in plan["runs"]:
        if "seeds" in r and not set(r["seeds"]) <= set(plan["seeds"]):
            raise UserError(f"{path}: run {r['name']!r}: seeds {r['seeds']} must be among the plan's {plan['seeds']}")
    tw = plan.get("test_world")
    if tw is not None and (not isinstance(tw, dict) or "dataroot" not in tw):
        raise UserError(f"{path}: test_world needs a dataroot (a world the training never sees)")
    if tw is not None and Path(tw["dataroot"]).resolve() == Path(plan["dataroot"]).resolve():
        raise UserError(f"{path}: test_world.dataroot is the training world {plan['dataroot']}: it must be another")
    if "alpha" in plan and not (isinstance(plan["alpha"], (int, float)) and 0 < plan["alpha"] < 1):
        raise UserError(f"{path}: alpha {plan['alpha']!r}: a significance level between 0 and 1")
    validate_sections(path, plan)
    validate_rl(path, plan)
    validate_choices(path, plan)
    return plan


def plan_jobs(plan: dict) -> list[tuple[int, dict]]:
    """The plan's (seed, run) jobs, seed-major; a run with its own ``seeds`` runs only those."""
    return [(seed, run) for seed in plan["seeds"] for run in plan["runs"] if seed in run.get("seeds", plan["seeds"])]


def run_spec(plan: dict, run: dict, seed: int, extra: list[str]) -> dict[str, Any]:
    """What decides a (run, seed)'s result: a finished run with the same spec is not run again."""
    keys = ("name", "config", "overlays", "args")
    return {"run": {k: run.get(k) for k in keys}, "seed": seed, "dataroot": plan["dataroot"],
            "preset": plan.get("preset", "bench"), "common": list(plan.get("common", [])), "extra": list(extra)}
