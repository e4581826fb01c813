"""The lab's tools, not training code: the experiment runner, its report, the ceilings.

- :mod:`~coirl.experiments.runner`: ``coirl experiments``: a plan's runs over seeds, results.json, results.md
- :mod:`~coirl.experiments.plan`: the plan's fields, checked
- :mod:`~coirl.experiments.report`: the document, the sections a plan declares (:data:`~coirl.experiments.report.SECTIONS`)
- :mod:`~coirl.experiments.rl_report`: the RL sections (goal, controls, mechanisms, test-world tables)
- :mod:`~coirl.experiments.choices`: the plan's record of which world each choice read
- :mod:`~coirl.experiments.verdicts`, :mod:`~coirl.experiments.stats`: exact permutation tests, Holm's correction
- :mod:`~coirl.experiments.aggregate`, :mod:`~coirl.experiments.tables`, :mod:`~coirl.experiments.plots`: cells, tables, PNGs
- :mod:`~coirl.experiments.ceilings`: ``coirl data ceilings``, what simple predictors reach on a world

The runner's entry points are importable from here (``from coirl.experiments import run_plan``),
loaded on first use so that ``coirl.experiments.ceilings`` stays light.
"""

from __future__ import annotations

_RUNNER = ("run_plan", "render", "experiments_main")
_PLAN = ("load_plan", "plan_jobs", "run_spec")
__all__ = [*_RUNNER, *_PLAN]


def __getattr__(name: str):
    if name in _RUNNER:
        from coirl.experiments import runner

        return getattr(runner, name)
    if name in _PLAN:
        from coirl.experiments import plan

        return getattr(plan, name)
    raise AttributeError(f"module 'coirl.experiments' has no attribute {name!r}")
