"""A row's values over its seeds, from results.json, and the ``mean ± std`` cell of the tables.

A result is one (run, seed) of a plan (:func:`coirl.experiments.runner.run_plan`); a value is
read from it by a dotted path (``"test_world.il.Col_avg"``) or a function of the result.
"""

from __future__ import annotations

import math
import statistics
from typing import Any, Callable

ACTOR_LABEL = {"il": "IL actor", "rl": "RL actor"}

Getter = str | Callable[[dict], Any]


def lookup(obj: dict, path: str) -> Any:
    """``obj["a"]["b"]`` for ``path = "a.b"``; KeyError or TypeError when a part is missing."""
    for part in path.split("."):
        obj = obj[part]
    return obj


def runs_of(results: list[dict], name: str) -> list[dict]:
    """The results (one per seed) of the row ``name``."""
    return [r for r in results if r["name"] == name]


def names(results: list[dict]) -> list[str]:
    """The rows in their first-seen order."""
    return list(dict.fromkeys(r["name"] for r in results))


def seed_values(results: list[dict], name: str, get: Getter) -> list[float]:
    """The finite values of ``get`` (a dotted path or a function of a result) over the seeds of
    the row ``name``; a seed without it (missing key, None, NaN) gives none."""
    out = []
    for r in runs_of(results, name):
        try:
            v = lookup(r, get) if isinstance(get, str) else get(r)
        except (KeyError, TypeError):
            continue
        if v is not None and not (isinstance(v, float) and math.isnan(v)):
            out.append(float(v))
    return out


def agg(values: list[float]) -> str:
    """``mean ± std`` over seeds (3 decimals, sample std); one value alone; ``n/a`` for none."""
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return f"{vals[0]:.3f}"
    return f"{statistics.mean(vals):.3f} ± {statistics.stdev(vals):.3f}"
