"""The tables of a results document that carry no verdict: the paper's table (mean ± std over
seeds), convergence of the budget, the competition's decisions."""

from __future__ import annotations

import statistics

from coirl.callbacks.test_report import COLUMNS
from coirl.experiments.aggregate import ACTOR_LABEL, agg

CONVERGED_PCT = 2.0  # the plan's budget rule: val L2 avg changes by less than 2 % over the last 20 %


def paper_table(rows: list[dict]) -> list[str]:
    """Paper-format rows (L2 1s/2s/3s/avg, Col 1s/2s/3s/avg, L2xCol), mean ± std over seeds."""
    head = "| planner | " + " | ".join(COLUMNS) + " | seeds |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        for actor, summary in r["test"].items():
            groups.setdefault((r["name"], actor), []).append(summary)
    for (name, actor), summaries in groups.items():
        label = f"{name}: {ACTOR_LABEL.get(actor, 'baseline ' + actor)}"
        cells = [agg([s.get(c, float("nan")) for s in summaries]) for c in COLUMNS]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {len(summaries)} |")
    return lines


def convergence(curve: list[list[float]], steps: int) -> tuple[float, float, float] | None:
    """(val L2 at the last validation at or before 80 % of ``steps``, at the end, change in %)."""
    if not curve or steps <= 0:
        return None
    early = [v for s, v in curve if s <= 0.8 * steps + 1e-9]
    if not early:
        return None
    a, b = early[-1], curve[-1][1]
    return a, b, 100.0 * (b - a) / a


def convergence_table(results: list[dict]) -> list[str]:
    """Per run and actor: val L2 avg at 80 % and 100 % of the iterations (mean ± std over seeds),
    the change in percent, and how many seeds changed by less than :data:`CONVERGED_PCT`."""
    lines = ["| run | actor | val L2 avg at 80 % | at 100 % | change % | seeds within 2 % |", "|---|---|---|---|---|---|"]
    groups: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    for r in results:
        for actor, curve in (r.get("val_curve") or {}).items():
            c = convergence(curve, r["steps"])
            if c is not None:
                groups.setdefault((r["name"], actor), []).append(c)
    for (name, actor), cs in groups.items():
        ok = sum(1 for c in cs if abs(c[2]) < CONVERGED_PCT)
        lines.append(f"| {name} | {ACTOR_LABEL[actor]} | {agg([c[0] for c in cs])} | {agg([c[1] for c in cs])} | "
                     f"{agg([c[2] for c in cs])} | {ok} of {len(cs)} |")
    return lines if groups else []


def competition_counts(competition: dict | None) -> dict[str, int]:
    """Comparisons, kept / merged / replaced, and wins of each actor in one run's history."""
    h = (competition or {}).get("history", [])
    out = {"comparisons": len(h)}
    for action in ("keep", "merge", "replace"):
        out[action] = sum(1 for x in h if x["action"] == action)
    for actor in ("il", "rl"):
        out[f"wins_{actor}"] = sum(1 for x in h if x["winner"] == actor)
    return out


def competition_table(results: list[dict]) -> list[str]:
    """One line per run with a competition: its decisions and the score gaps it saw."""
    lines = ["| run | seed | comparisons | kept | merged | replaced | IL wins | RL wins | score gap IL - RL: median (min, max) |",
             "|---|---|---|---|---|---|---|---|---|"]
    n = 0
    for r in results:
        if not r.get("competition"):
            continue
        c = competition_counts(r["competition"])
        gaps = [x["score_il"] - x["score_rl"] for x in r["competition"]["history"]]
        gap = f"{statistics.median(gaps):.2f} ({min(gaps):.2f}, {max(gaps):.2f})" if gaps else "n/a"
        lines.append(f"| {r['name']} | {r['seed']} | {c['comparisons']} | {c['keep']} | {c['merge']} | {c['replace']} | "
                     f"{c['wins_il']} | {c['wins_rl']} | {gap} |")
        n += 1
    return lines if n else []
