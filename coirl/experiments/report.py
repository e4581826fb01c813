"""docs/results.md from the experiment runner's results.json (:mod:`coirl.experiments.runner`).

Every number in the document is computed from the JSON, so ``coirl experiments --render-only``
rewrites the same document from the same file; the plan's ``notes``, ``caveats`` and the text of
its ``choices`` are the only hand-written parts. The plan declares the document: its
``sections`` list names functions of :data:`SECTIONS` (:data:`DEFAULT_SECTIONS` when absent),
rendered in that order after the header. What a section compares is the plan's to say::

    claims:    [{claim: "CoIRL-AD beats LAW in-city", model: CoIRL-AD, baseline: LAW}, ...]
    ablations: [{question: "the competition", full: CoIRL-AD, ablated: CoIRL-AD w/o comp}, ...]
    baselines: {LAW: [rows compared with LAW's IL actor], ...}
    caveats:   [what every reader must know first, ...]
    alpha:     0.05   # the significance level of the verdicts

Every comparison a declared section prints a verdict for is tested and corrected together
(:mod:`coirl.experiments.verdicts`): one family per document, its size printed with each verdict.
"""

from __future__ import annotations

from coirl.config import UserError
from coirl.experiments.aggregate import ACTOR_LABEL, agg, seed_values
from coirl.experiments.choices import section as choices_section
from coirl.experiments.goal_report import account_section, goal_comparisons as ladder_goal_comparisons, goal_section
from coirl.experiments.ladder_report import (diagnostics_section, ladder_comparisons, ladder_final_section, ladder_section,
                                             ladder_verdicts)
from coirl.experiments.rl_report import (closed_loop_section, control_comparisons, controls, exchanges_section,
                                         goal, goal_comparisons, instruments_section, mechanism_comparisons,
                                         mechanisms, open_loop_section)
from coirl.experiments.tables import CONVERGED_PCT, competition_table, convergence_table, paper_table
from coirl.experiments.stats import seeds_needed
from coirl.experiments.verdicts import ALPHA, cells, columns, comparison, family, judge, phrase, significant, table


def _plan(doc: dict) -> dict:
    return doc.get("plan", doc)


def _metric_parts(doc: dict, ctx: dict, key: str, rows: list[dict], m: str, b: str, actor: str,
                  words: tuple[str, str], bold: bool = False) -> list[str]:
    """``L2 avg A vs B m: lower by d (p; Holm): verdict`` and the same for Col avg."""
    parts = []
    for metric, unit in (("L2_avg", "m"), ("Col_avg", "%")):
        test = ctx["tests"].get(f"{key}|{actor}|{metric}")
        if test is None:
            continue
        v = judge(test, ctx["alpha"], words)
        a, base = seed_values(rows, m, f"test.{actor}.{metric}"), seed_values(rows, b, f"test.{actor}.{metric}")
        parts.append(f"{metric.replace('_avg', ' avg')} {agg(a)} vs {agg(base)} {unit}: {phrase(test)}: " + (f"**{v}**" if bold else v))
    return parts


def _pair_comparisons(key: str, rows: list[dict], m: str, b: str, actors: tuple[str, ...]) -> list[dict]:
    return [comparison(f"{key}|{actor}|{metric}", seed_values(rows, m, f"test.{actor}.{metric}"),
                       seed_values(rows, b, f"test.{actor}.{metric}")) for actor in actors for metric in ("L2_avg", "Col_avg")]


def _claim_pairs(doc: dict) -> list[tuple[str, list[dict], str, str]]:
    """(claim, rows, model, baseline) of the plan's claims and its long-tail subsets."""
    out = [(c["claim"], doc["results"], c["model"], c["baseline"]) for c in _plan(doc).get("claims") or []]
    lt, rows = _plan(doc).get("longtail"), [r for r in doc.get("longtail", []) if r.get("test")]
    if lt and rows:
        for kind in ("l2", "collision"):
            out.append((f"{lt['model']} beats {lt['baseline']} on the long-tail {kind} subset", rows,
                        f"{lt['model']} (long-tail {kind})", f"{lt['baseline']} (long-tail {kind})"))
    return out


def claim_comparisons(doc: dict) -> list[dict]:
    return [c for claim, rows, m, b in _claim_pairs(doc) for c in _pair_comparisons(f"claims|{claim}", rows, m, b, ("il",))]


def claims(doc: dict, ctx: dict) -> list[str]:
    """``## The paper's claims``: the deployed IL actors of each claim's model and baseline."""
    lines = []
    for claim, rows, m, b in _claim_pairs(doc):
        parts = _metric_parts(doc, ctx, f"claims|{claim}", rows, m, b, "il", ("reproduced", "contradicted"), bold=True)
        if parts:
            lines.append(f"- {claim} (deployed IL actors, {m} vs {b}): " + "; ".join(parts))
    return ["## The paper's claims", "", *lines, ""] if lines else []


def ablation_comparisons(doc: dict) -> list[dict]:
    return [c for a in _plan(doc).get("ablations") or []
            for c in _pair_comparisons(f"ablations|{a['question']}", doc["results"], a["full"], a["ablated"], ("il", "rl"))]


def ablations(doc: dict, ctx: dict) -> list[str]:
    """``## Ablations``: the full row against the ablated one, per actor."""
    lines = []
    for a in _plan(doc).get("ablations") or []:
        for actor in ("il", "rl"):
            parts = _metric_parts(doc, ctx, f"ablations|{a['question']}", doc["results"], a["full"], a["ablated"], actor,
                                  ("better with it", "worse with it"))
            if parts:
                lines.append(f"- {a['question']} ({ACTOR_LABEL[actor]}s, {a['full']} vs {a['ablated']}): " + "; ".join(parts))
    return ["## Ablations", "", "\"better with it\": the full row's seed mean is significantly lower than the ablated row's.",
            "", *lines, ""] if lines else []


def baseline_comparisons(doc: dict) -> list[dict]:
    out, res = [], doc["results"]
    for base, others in (_plan(doc).get("baselines") or {}).items():
        for name in (n for n in others if n != base):
            for actor in ("il", "rl"):
                out += [comparison(f"baselines|{base}|{name}|{actor}|{metric}", seed_values(res, name, f"test.{actor}.{metric}"),
                                   seed_values(res, base, f"test.il.{metric}")) for metric in ("L2_avg", "Col_avg")]
    return out


def baselines(doc: dict, ctx: dict) -> list[str]:
    """``## Each row against its baseline``: each row's actors against its baseline's IL actor
    (the plan's ``baselines``: baseline row -> the rows of its setting), a table."""
    rows, res = [], doc["results"]
    for base, others in (_plan(doc).get("baselines") or {}).items():
        for name in (n for n in others if n != base):
            for actor in ("il", "rl"):
                for metric in ("L2_avg", "Col_avg"):
                    test = ctx["tests"].get(f"baselines|{base}|{name}|{actor}|{metric}")
                    if test is not None:
                        a, b = seed_values(res, name, f"test.{actor}.{metric}"), seed_values(res, base, f"test.il.{metric}")
                        rows.append([name, ACTOR_LABEL[actor], base, metric.replace("_avg", " avg"), agg(a), agg(b),
                                     *cells(test), judge(test, ctx["alpha"])])
    if not rows:
        return ["## Each row against its baseline", "", "- (no baseline in this plan)", ""]
    head = ["row", "actor", "baseline (IL actor)", "metric", "row's", "baseline's", *columns(len(ctx["tests"])), "verdict"]
    return ["## Each row against its baseline", "", *table(head, rows), ""]


def verdicts(doc: dict, ctx: dict) -> list[str]:
    """``## Verdicts``: the test, the correction, the family (count per section) and what these
    seed counts allow."""
    tests, alpha = ctx["tests"], ctx["alpha"]
    if not tests:
        return []
    counts = ", ".join(f"{name} {n}" for name, n in ctx["counts"].items() if n)
    n_sig = sum(significant(t, alpha) for t in tests.values())
    floor = min(t["smallest"] for t in tests.values())
    lines = ["## Verdicts", "",
             f"Each comparison of two rows over seeds gives the measured difference of the seed means, the exact two-sided "
             f"permutation p (every split of the pooled seed values; against a constant, every sign flip), and that p "
             f"adjusted with Holm's method over all {len(tests)} comparisons of this document ({counts}). A difference is "
             f"significant when its adjusted p is below {alpha:g}: {n_sig} of {len(tests)} are."]
    if floor * len(tests) >= alpha:
        need = seeds_needed(alpha, len(tests))
        lines.append(f"With these seed counts the smallest p the test can give is {floor:.3f}, so no comparison here can be "
                     f"significant after the correction (its first step needs p below {alpha:g} / {len(tests)}): a verdict of "
                     "no significant difference says the seeds are too few to tell, not that the rows are equal. "
                     + (f"Over {len(tests)} comparisons that takes at least {need} seeds a row." if need else ""))
    return [*lines, ""]


def caveats(doc: dict, ctx: dict) -> list[str]:
    items = _plan(doc).get("caveats") or []
    return ["## Caveats", "", *(f"- {' '.join(str(c).split())}" for c in items), ""] if items else []


def notes(doc: dict, ctx: dict) -> list[str]:
    text = _plan(doc).get("notes")
    return ["## Notes", "", str(text).strip(), ""] if text else []


def planners(doc: dict, ctx: dict) -> list[str]:
    return ["## Planners", "", *paper_table(doc["results"]), ""]


def convergence(doc: dict, ctx: dict) -> list[str]:
    conv = convergence_table(doc["results"])
    return ["## Budget: convergence", "", f"Validation L2 avg at the last validation within 80 % of the iterations and at "
            f"the end; converged means a change of less than {CONVERGED_PCT:g} %.", "", *conv, ""] if conv else []


def competition(doc: dict, ctx: dict) -> list[str]:
    comp = competition_table(doc["results"])
    return ["## Competition", "", "Each comparison: keep (gap below min_gap), merge (soft, between the thresholds) or "
            "replace (above max_gap); the winner is the actor with the higher score.", "", *comp, ""] if comp else []


def longtail(doc: dict, ctx: dict) -> list[str]:
    if not doc.get("longtail"):
        return []
    lines = ["## Long-tail subsets", "", *paper_table([r for r in doc["longtail"] if r["test"]]), ""]
    lines += [f"- {r['name']}, seed {r['seed']}: {r['n_tokens']} samples in the subset" for r in doc["longtail"]]
    return [*lines, ""]


def training(doc: dict, ctx: dict) -> list[str]:
    rows = [f"| {r['name']} | {r['seed']} | {r['steps']} | {r['seconds'] / 60:.1f} |" for r in doc["results"]]
    return ["## Training", "", "| run | seed | steps | minutes |", "|---|---|---|---|", *rows, ""]


def plots(doc: dict, ctx: dict) -> list[str]:
    return [line for p in ctx["plots"] for line in (f"![{p}]({p})", "")]


# name -> (the section's lines, the comparisons it prints verdicts for or None)
SECTIONS = {
    "caveats": (caveats, None), "verdicts": (verdicts, None), "choices": (choices_section, None),
    "goal": (goal, goal_comparisons), "controls": (controls, control_comparisons),
    "open_loop_test_world": (open_loop_section, None), "closed_loop_test_world": (closed_loop_section, None),
    "instruments": (instruments_section, None), "mechanisms": (mechanisms, mechanism_comparisons),
    "exchanges": (exchanges_section, None),
    "claims": (claims, claim_comparisons), "ablations": (ablations, ablation_comparisons), "notes": (notes, None),
    "planners": (planners, None), "convergence": (convergence, None), "competition": (competition, None),
    "baselines": (baselines, baseline_comparisons), "longtail": (longtail, None), "training": (training, None),
    "plots": (plots, None), "ladder": (ladder_section, None), "ladder_verdicts": (ladder_verdicts, ladder_comparisons),
    "diagnostics": (diagnostics_section, None), "ladder_final": (ladder_final_section, None),
    "ladder_goal": (goal_section, ladder_goal_comparisons), "ladder_account": (account_section, None),
}
DEFAULT_SECTIONS = ("caveats", "verdicts", "choices", "claims", "ablations", "notes", "planners", "convergence",
                    "competition", "baselines", "longtail", "training", "plots")


def section_names(plan: dict) -> list[str]:
    return list(plan.get("sections") or DEFAULT_SECTIONS)


def validate(path: str, plan: dict) -> None:
    """UserError naming the file and field for an unknown or repeated section, or a row of the
    claims, ablations or baselines that is not a run of the plan."""
    listed = plan.get("sections")
    if listed is not None:
        if not isinstance(listed, list) or len(set(listed)) != len(listed):
            raise UserError(f"{path}: sections: a list of distinct names of {', '.join(SECTIONS)}")
        unknown = [s for s in listed if s not in SECTIONS]
        if unknown:
            raise UserError(f"{path}: sections: unknown {unknown}; known: {', '.join(SECTIONS)}")
    runs = {r["name"] for r in plan["runs"]}
    named = [(f"claims[{i}]", [c["model"], c["baseline"]]) for i, c in enumerate(plan.get("claims") or [])]
    named += [(f"ablations[{i}]", [a["full"], a["ablated"]]) for i, a in enumerate(plan.get("ablations") or [])]
    named += [(f"baselines.{b}", [b, *rows]) for b, rows in (plan.get("baselines") or {}).items()]
    for where, rows in named:
        unknown = [n for n in rows if n not in runs]
        if unknown:
            raise UserError(f"{path}: {where}: {unknown} are not runs of the plan")


def header(doc: dict) -> list[str]:
    """The document's first lines: command, training code, machine, wall time, plan."""
    plan, results = doc["plan"], doc["results"]
    commits = sorted({r.get("commit", "unknown") for r in results})
    steps = sorted({r["steps"] for r in results})
    lines = [
        "# Results on the synthetic world", "", f"Produced by `{doc['command']}` on {doc['date']}.", "",
        f"- Training code: commit {', '.join(commits)} (the last commit that changed the training path, recorded by every run; `+dirty`: uncommitted changes to it).",
        f"- Machine: {doc.get('machine', 'not recorded')}.",
        f"- Wall time: {doc['seconds'] / 60:.1f} min for this invocation; {doc.get('run_seconds', doc['seconds']) / 60:.1f} min "
        "of training and testing summed over the runs (runs kept from an interrupted invocation count with their own time).",
        f"- Plan `{doc['plan_file']}`: dataroot `{plan['dataroot']}`, preset `{plan.get('preset', 'bench')}`, "
        f"seeds {plan['seeds']}, overlays {plan.get('common', [])}; {len(results)} runs of {', '.join(map(str, steps))} iterations.",
        "", "L2 in metres, collision in percent (ST-P3 raster protocol, averaged over 1..2k steps); "
        "mean ± standard deviation over seeds. Baseline rows: constant velocity and per-command mean trajectory.", "",
    ]
    reused: dict[tuple, set] = {}
    for r in results:
        if r.get("reused_from"):
            reused.setdefault((r["name"], r["reused_from"]["from"], r["reused_from"]["name"]), set()).add(r.get("commit"))
    lines += [f"- {name}: reused from `{src}` (its row `{old}`, trained with commit {', '.join(sorted(map(str, c)))}): "
              "not trained again by this plan." for (name, src, old), c in reused.items()] + ([""] if reused else [])
    return lines + [f"- {r['name']}: {r['note']}" for r in results if "note" in r]


def render_markdown(doc: dict, plot_files: list[str]) -> str:
    """The whole results document: the header, then the plan's sections in its order."""
    chosen = section_names(doc["plan"])
    comps = {name: SECTIONS[name][1](doc) for name in chosen if SECTIONS[name][1]}
    tests = family([c for cs in comps.values() for c in cs])
    counts = {name: sum(c["key"] in tests for c in cs) for name, cs in comps.items()}
    ctx = {"plots": plot_files, "tests": tests, "counts": counts, "alpha": float(doc["plan"].get("alpha") or ALPHA)}
    lines = header(doc)
    for name in chosen:
        lines += SECTIONS[name][0](doc, ctx)
    return "\n".join(lines)
