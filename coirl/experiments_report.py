"""docs/results.md from the experiment runner's results.json (:mod:`coirl.experiments`).

Every number in the document is computed here from the JSON, so ``coirl experiments
--render-only`` rewrites the same document from the same file; the plan's ``notes`` are the
only hand-written text. Sections: header (commit, machine, wall time), convergence of the
budget, the paper's table (mean ± std over seeds), the competition's decisions, the paper's
claims with a verdict each, long-tail subsets, per-run cost, plots.
"""

from __future__ import annotations

import math
import os
import statistics
from pathlib import Path

from coirl.callbacks.test_report import COLUMNS

ACTOR_LABEL = {"il": "IL actor", "rl": "RL actor"}
CONVERGED_PCT = 2.0  # the plan's budget rule: val L2 avg changes by less than 2 % over the last 20 %
# What a plan compares is the plan's to say (its ``claims``, ``ablations`` and ``baselines`` keys):
#   claims:    [{claim: "CoIRL-AD beats LAW in-city", model: CoIRL-AD, baseline: LAW}, ...]
#   ablations: [{question: "the competition", full: CoIRL-AD, ablated: CoIRL-AD w/o comp}, ...]
#   baselines: {LAW: [rows compared with LAW's IL actor], ...}


def _plan(doc_or_plan: dict) -> dict:
    return doc_or_plan.get("plan", doc_or_plan)


def _values(results: list[dict], name: str, actor: str, key: str) -> list[float]:
    return [r["test"][actor][key] for r in results if r["name"] == name and actor in r.get("test", {})
            and key in r["test"][actor] and not math.isnan(r["test"][actor][key])]


def agg(values: list[float]) -> str:
    """``mean ± std`` over seeds (3 decimals); one value alone; ``n/a`` for none."""
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return f"{vals[0]:.3f}"
    return f"{statistics.mean(vals):.3f} ± {statistics.stdev(vals):.3f}"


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


def seed_gap(model: list[float], base: list[float]) -> tuple[float, float]:
    """The verdict rule's two numbers: the difference of the seed means (model - base) and the
    spread it is judged against, the larger of the two seed standard deviations."""
    spread = max(statistics.stdev(v) if len(v) > 1 else 0.0 for v in (model, base))
    return statistics.mean(model) - statistics.mean(base), spread


def verdict(model: list[float], base: list[float], words: tuple[str, str] = ("reproduced", "not reproduced")) -> str:
    """``words[0]`` (the model's seed mean is lower by more than the larger seed std),
    ``words[1]`` (higher by more than that), else ``within seed spread``."""
    if not model or not base:
        return "not measured"
    diff, spread = seed_gap(model, base)
    if abs(diff) <= spread:
        return "within seed spread"
    return words[0] if diff < 0 else words[1]


def _compare(rows: list[dict], name_m: str, name_b: str, actor: str,
             words: tuple[str, str] = ("reproduced", "not reproduced"), bold: bool = False) -> list[str]:
    """``L2 avg <m> vs <b> m: <verdict>`` and the same for Col avg, for the rows' ``actor``."""
    parts = []
    for key, unit in (("L2_avg", "m"), ("Col_avg", "%")):
        m, b = _values(rows, name_m, actor, key), _values(rows, name_b, actor, key)
        if m and b:
            v = verdict(m, b, words)
            parts.append(f"{key.replace('_avg', ' avg')} {agg(m)} vs {agg(b)} {unit}: " + (f"**{v}**" if bold else v))
    return parts


def _claim_line(claim: str, rows: list[dict], name_m: str, name_b: str) -> str:
    parts = _compare(rows, name_m, name_b, "il", bold=True)
    return f"- {claim} (deployed IL actors, {name_m} vs {name_b}): " + "; ".join(parts)


def claims(doc: dict) -> list[str]:
    """One sentence per claim of the plan (``claims``), with the numbers and a :func:`verdict` per metric."""
    results, lines = doc["results"], []
    for c in _plan(doc).get("claims") or []:
        name_m, name_b = c["model"], c["baseline"]
        if _values(results, name_m, "il", "L2_avg") and _values(results, name_b, "il", "L2_avg"):
            lines.append(_claim_line(c["claim"], results, name_m, name_b))
    lt = doc.get("plan", {}).get("longtail")
    rows = [r for r in doc.get("longtail", []) if r.get("test")]
    if lt and rows:
        for kind in ("l2", "collision"):
            m, b = f"{lt['model']} (long-tail {kind})", f"{lt['baseline']} (long-tail {kind})"
            if _values(rows, m, "il", "L2_avg") and _values(rows, b, "il", "L2_avg"):
                lines.append(_claim_line(f"CoIRL-AD beats LAW on the long-tail {kind} subset", rows, m, b))
    lines.append("- Verdict rule: a difference of seed means larger than the larger of the two seed standard "
                 "deviations counts; anything smaller is within seed spread.")
    return lines


def ablations(doc: dict) -> list[str]:
    """One sentence per ablation of the plan (``ablations``): the full row against the ablated one, per actor."""
    results, lines = doc["results"], []
    for a in _plan(doc).get("ablations") or []:
        question, full, ablated = a["question"], a["full"], a["ablated"]
        for actor in ("il", "rl"):
            parts = _compare(results, full, ablated, actor, ("better with it", "worse with it"))
            if parts:
                lines.append(f"- {question} ({ACTOR_LABEL[actor]}s, {full} vs {ablated}): " + "; ".join(parts))
    return lines


def findings(doc: dict) -> list[str]:
    """Plain comparisons of seed means: each run's actors against its baseline's IL actor (the
    plan's ``baselines``: baseline row -> the rows of its setting)."""
    results = doc["results"]
    def mean(name: str, actor: str, key: str) -> float | None:
        vals = _values(results, name, actor, key)
        return statistics.mean(vals) if vals else None

    out = []
    for base, others in (_plan(doc).get("baselines") or {}).items():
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
    return out or ["- (no baseline in this plan)"]


def _save(fig, out_dir: Path, name: str) -> str:
    import matplotlib.pyplot as plt

    tmp = out_dir / f".tmp-{name}"
    fig.savefig(tmp, dpi=90, format="png")
    os.replace(tmp, out_dir / name)  # atomic: a reader never sees half a picture
    plt.close(fig)
    return name


def _mean_series(runs: list[dict], get) -> tuple[list[float], list[float]]:
    """Seed mean of a per-step series over the steps every seed has."""
    per = [dict(get(r)) for r in runs]
    steps = sorted(set.intersection(*(set(p) for p in per))) if per else []
    return steps, [statistics.mean(p[s] for p in per) for s in steps]


def write_plots(results: list[dict], out_dir: Path) -> list[str]:
    """PNG plots (seed means per run): validation L2, competition wins and score gap, the critic's
    value of imagined states V_ref(s'_hat), the IL-RL trajectory gap. Returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["name"] for r in results))
    by_name = {n: [r for r in results if r["name"] == n] for n in names}
    files: list[str] = []
    if any(r.get("val_curve") for r in results):
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
        for ax, actor in zip(axes, ("il", "rl")):
            for n, runs in by_name.items():
                runs = [r for r in runs if (r.get("val_curve") or {}).get(actor)]
                if runs:
                    steps, ys = _mean_series(runs, lambda r, a=actor: [tuple(p) for p in r["val_curve"][a]])
                    ax.plot(steps, ys, marker="o", ms=3, label=n)
            ax.set_title(f"{ACTOR_LABEL[actor]}: validation L2 avg (seed mean)")
            ax.set_xlabel("iteration")
        axes[0].set_ylabel("m")
        axes[0].legend(fontsize=6)
        fig.tight_layout()
        files.append(_save(fig, out_dir, "val_l2.png"))
    comp = [r for r in results if (r.get("competition") or {}).get("history")]
    if comp:
        fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
        for r in comp:
            h = r["competition"]["history"]
            steps = [x["step"] for x in h]
            wins_rl = [sum(1 for y in h[: i + 1] if y["winner"] == "rl") for i in range(len(h))]
            axes[0].plot(steps, wins_rl, marker="o", ms=3, label=f"{r['name']} s{r['seed']}")
            axes[1].plot(steps, [x["score_il"] - x["score_rl"] for x in h], marker="o", ms=3,
                         label=f"{r['name']} s{r['seed']}")
        axes[0].set_ylabel("accumulated RL wins")
        axes[1].set_ylabel("score IL - RL")
        axes[1].set_xlabel("iteration")
        axes[0].legend(fontsize=5)
        fig.tight_layout()
        files.append(_save(fig, out_dir, "competition_wins.png"))
    for key, fname, ylabel in (("v_ref_next", "critic_imagined_value.png", "mean V_ref(s'_hat)"),
                               ("il_rl_gap", "il_rl_gap.png", "L2 gap IL vs RL mean trajectory (m)")):
        series = {n: [r for r in runs if any(key in d for d in r.get("diagnostics", []))] for n, runs in by_name.items()}
        series = {n: runs for n, runs in series.items() if runs}
        if not series:
            continue
        fig, ax = plt.subplots(figsize=(6, 3.2))
        for n, runs in series.items():
            steps, ys = _mean_series(runs, lambda r, k=key: [(d["step"], d[k]) for d in r["diagnostics"] if k in d])
            ax.plot(steps, ys, label=n)
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel + " (seed mean)")
        ax.legend(fontsize=6)
        fig.tight_layout()
        files.append(_save(fig, out_dir, fname))
    return files


def render_markdown(doc: dict, plots: list[str], extra: list[str] = ()) -> str:
    """The whole results document (see the module docstring); ``extra``: sections placed before the
    paper's claims (the RL side's, :func:`coirl.rl_report.sections`)."""
    plan, results = doc["plan"], doc["results"]
    commits = sorted({r.get("commit", "unknown") for r in results})
    steps = sorted({r["steps"] for r in results})
    lines = [
        "# Results on the synthetic world",
        "",
        f"Produced by `{doc['command']}` on {doc['date']}.",
        "",
        f"- Training code: commit {', '.join(commits)} (the last commit that changed the training path, recorded by every run; `+dirty`: uncommitted changes to it).",
        f"- Machine: {doc.get('machine', 'not recorded')}.",
        f"- Wall time: {doc['seconds'] / 60:.1f} min for this invocation; {doc.get('run_seconds', doc['seconds']) / 60:.1f} min "
        "of training and testing summed over the runs (runs kept from an interrupted invocation count with their own time).",
        f"- Plan `{doc['plan_file']}`: dataroot `{plan['dataroot']}`, preset `{plan.get('preset', 'bench')}`, "
        f"seeds {plan['seeds']}, overlays {plan.get('common', [])}; {len(results)} runs of {', '.join(map(str, steps))} iterations.",
        "",
        "L2 in metres, collision in percent (ST-P3 raster protocol, averaged over 1..2k steps); "
        "mean ± standard deviation over seeds. Baseline rows: constant velocity and per-command mean trajectory.",
        "",
    ]
    for r in results:
        if "note" in r:
            lines.append(f"- {r['name']}: {r['note']}")
    lines += list(extra)
    lines += ["## The paper's claims", "", *claims(doc), ""]
    abl = ablations(doc)
    if abl:
        lines += ["## Ablations", "", "The same verdict rule; \"better with it\" means the full row's seed mean is "
                  "lower than the ablated row's by more than the larger seed std.", "", *abl, ""]
    if plan.get("notes"):
        lines += ["## Notes", "", str(plan["notes"]).strip(), ""]
    lines += ["## Planners", "", *paper_table(results), ""]
    conv = convergence_table(results)
    if conv:
        lines += ["## Budget: convergence", "",
                  f"Validation L2 avg at the last validation within 80 % of the iterations and at the end; "
                  f"converged means a change of less than {CONVERGED_PCT:g} %.", "", *conv, ""]
    comp = competition_table(results)
    if comp:
        lines += ["## Competition", "", "Each comparison: keep (gap below min_gap), merge (soft, between the "
                  "thresholds) or replace (above max_gap); the winner is the actor with the higher score.", "", *comp, ""]
    lines += ["## Each row against its baseline", "", *findings(doc), ""]
    if doc.get("longtail"):
        lines += ["## Long-tail subsets", "", *paper_table([r for r in doc["longtail"] if r["test"]]), ""]
        for r in doc["longtail"]:
            lines.append(f"- {r['name']}, seed {r['seed']}: {r['n_tokens']} samples in the subset")
        lines.append("")
    lines += ["## Training", "", "| run | seed | steps | minutes |", "|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['name']} | {r['seed']} | {r['steps']} | {r['seconds'] / 60:.1f} |")
    lines.append("")
    for p in plots:
        lines += [f"![{p}]({p})", ""]
    return "\n".join(lines)
