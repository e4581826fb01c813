"""The RL sections of a results document (issue 24), for a plan with a ``test_world``.

Each is a section of :data:`coirl.experiments.report.SECTIONS` that a plan names in its
``sections`` list; what it compares is the plan's to declare::

    goal:        # each row's deployed (IL) actor against the baseline's, one line per row
      baseline: LAW
      rows: [CoIRL-AD, ...]
      criteria:  # value: a dotted path in a result; against: a dotted path in the document (a constant)
        - {label: Col avg, value: test_world.il.Col_avg, want: lower}
        - {label: PDMS against constant velocity, value: sim.pdms, against: test_world_baselines.cv.pdms, want: higher}
    controls:    # a row against its control, on each value
      values: [{label: test-world Col avg (IL), value: test_world.il.Col_avg}, ...]
      pairs: [{row: acting comp, control: second imitator, confounded: why (when it changes more than one thing)}]
    mechanisms:  # each row against one it changes one thing of, on each value and each instrument
      against: observer
      rows: [observer sigma offset, ...]
      values: [{label: RL actor Col avg, value: test_world.rl.Col_avg}, ...]

Sections: ``goal``, ``controls``, ``open_loop_test_world``, ``closed_loop_test_world``,
``instruments`` (:mod:`coirl.rl.instruments` over the last 20 % of each run), ``mechanisms``,
``exchanges`` (what each competition wrote into the deployed actor). Verdicts are those of
:mod:`coirl.experiments.verdicts`; every number is computed here from the JSON.
"""

from __future__ import annotations

import math
import statistics

from coirl.config import UserError
from coirl.experiments.aggregate import ACTOR_LABEL, agg, lookup, names, runs_of, seed_values
from coirl.experiments.choices import chosen_rows, statement
from coirl.experiments.verdicts import WANTS, cells, columns, comparison, judge, met, table

PAIRS = ("12", "34", "56")
SIM_KEYS = (("PDMS", "pdms"), ("NC", "nc"), ("DAC", "dac"), ("EP", "ep"), ("collisions", "collisions"),
            ("at fault", "at_fault_collisions"))


# ------------------------------------------------------------------ the plan's fields
def run_args(run: dict) -> dict[str, str | None]:
    """A run's options: ``config``, ``overlays`` and each ``--option value`` of its ``args``."""
    out: dict[str, str | None] = {"config": run.get("config"), "overlays": str(run.get("overlays") or [])}
    args = [str(a) for a in run.get("args") or []]
    for i, a in enumerate(args):
        if a.startswith("--"):
            key, _, val = a.partition("=")
            out[key] = val if val else (args[i + 1] if i + 1 < len(args) and not args[i + 1].startswith("--") else None)
    return out


def changes(plan: dict, row: str, base: str) -> list[str]:
    """What ``row`` changes against ``base`` (the plan's runs): ``--option value`` for each option
    set differently or only in ``row``, ``--option (unset)`` for one only in ``base``."""
    runs = {r["name"]: r for r in plan["runs"]}
    a, b = run_args(runs[row]), run_args(runs[base])
    out = []
    for key in [*a, *(k for k in b if k not in a)]:
        if a.get(key) != b.get(key):
            out.append(f"{key} {a[key]}" if key in a else f"{key} (unset)")
    return out


def _need(path: str, where: str, spec, keys: tuple[str, ...]) -> None:
    if not isinstance(spec, dict) or any(k not in spec for k in keys):
        raise UserError(f"{path}: {where}: needs {', '.join(keys)}")


def _check_values(path: str, where: str, values) -> None:
    if not isinstance(values, list) or not values:
        raise UserError(f"{path}: {where}: a non-empty list of {{label, value}}")
    for i, v in enumerate(values):
        _need(path, f"{where}[{i}]", v, ("label", "value"))
        if "want" in v and v["want"] not in WANTS:
            raise UserError(f"{path}: {where}[{i}].want {v['want']!r}: one of {', '.join(WANTS)}")


def validate(path: str, plan: dict) -> None:
    """UserError naming the file and field for a malformed ``goal``, ``controls`` or
    ``mechanisms``, a row that is not a run, or a control that changes more than one thing
    without saying so (``confounded``)."""
    runs = {r["name"] for r in plan["runs"]}

    def rows(where: str, listed) -> None:
        unknown = [n for n in listed if n not in runs]
        if unknown:
            raise UserError(f"{path}: {where}: {unknown} are not runs of the plan")

    if plan.get("goal") is not None:
        _need(path, "goal", plan["goal"], ("baseline", "rows", "criteria"))
        rows("goal", [plan["goal"]["baseline"], *plan["goal"]["rows"]])
        _check_values(path, "goal.criteria", plan["goal"]["criteria"])
        if any("want" not in c for c in plan["goal"]["criteria"]):
            raise UserError(f"{path}: goal.criteria: every criterion needs `want` ({', '.join(WANTS)})")
    if plan.get("controls") is not None:
        _need(path, "controls", plan["controls"], ("values", "pairs"))
        _check_values(path, "controls.values", plan["controls"]["values"])
        for i, p in enumerate(plan["controls"]["pairs"]):
            _need(path, f"controls.pairs[{i}]", p, ("row", "control"))
            rows(f"controls.pairs[{i}]", [p["row"], p["control"]])
            diff = changes(plan, p["control"], p["row"])
            if len(diff) > 1 and not p.get("confounded"):
                raise UserError(f"{path}: controls.pairs[{i}]: {p['control']!r} changes {len(diff)} things against "
                                f"{p['row']!r} ({'; '.join(diff)}): say why it is a control anyway in `confounded:`")
    if plan.get("mechanisms") is not None:
        _need(path, "mechanisms", plan["mechanisms"], ("against", "rows", "values"))
        rows("mechanisms", [plan["mechanisms"]["against"], *plan["mechanisms"]["rows"]])
        _check_values(path, "mechanisms.values", plan["mechanisms"]["values"])


# ------------------------------------------------------------------ tables
def open_loop_table(results: list[dict]) -> list[str]:
    """Both actors on the test world: L2 and Col avg, and Col per step pair; mean ± std over seeds."""
    head = ("| row | actor | L2 avg (m) | Col avg (%) | " + " | ".join(f"Col steps {p[0]}-{p[1]}" for p in PAIRS)
            + " | " + " | ".join(f"L2 steps {p[0]}-{p[1]}" for p in PAIRS) + " |")
    lines = [head, "|" + "---|" * (4 + 2 * len(PAIRS))]
    for name in names(results):
        runs = [r for r in runs_of(results, name) if r.get("test_world")]
        actors = [a for a in ("il", "rl", "const_vel") if any(a in r["test_world"] for r in runs)]
        for actor in actors:
            if actor == "const_vel" and name != names(results)[0]:
                continue  # constant velocity once (the same world for every row)
            keys = ["L2_avg", "Col_avg", *(f"Col_steps{p}" for p in PAIRS), *(f"L2_steps{p}" for p in PAIRS)]
            cells = [agg(seed_values(runs, name, f"test_world.{actor}.{k}")) for k in keys]
            label = ACTOR_LABEL.get(actor, "constant velocity")
            lines.append(f"| {name if actor != 'const_vel' else 'baseline'} | {label} | " + " | ".join(cells) + " |")
    return lines


def closed_loop_table(results: list[dict], baselines: dict) -> list[str]:
    """The deployed actor in coirl sim on the test world; constant velocity and the expert once."""
    lines = ["| row | " + " | ".join(k for k, _ in SIM_KEYS) + " |", "|" + "---|" * (1 + len(SIM_KEYS))]
    for name in names(results):
        if any(r.get("sim") for r in runs_of(results, name)):
            lines.append(f"| {name} | " + " | ".join(agg(seed_values(results, name, f"sim.{k}")) for _, k in SIM_KEYS) + " |")
    for label, key in (("constant velocity", "cv"), ("expert (replayed)", "expert")):
        if baselines.get(key):
            lines.append(f"| {label} | " + " | ".join(f"{float(baselines[key][k]):.3f}" if k not in ("collisions", "at_fault_collisions")
                                                    else str(baselines[key][k]) for _, k in SIM_KEYS) + " |")
    return lines


def _last_fifth(history: list[dict], key: str) -> float | None:
    """Mean of ``key`` over the diagnostics rows of the last 20 % of a run's iterations."""
    rows = [h for h in history if key in h and not math.isnan(h[key])]
    if not rows:
        return None
    last = max(h["step"] for h in rows)
    tail = [h[key] for h in rows if h["step"] >= 0.8 * last]
    return statistics.mean(tail) if tail else None


def _mean_over_steps(history: list[dict], prefix: str) -> float | None:
    keys = sorted({k for h in history for k in h if k.startswith(prefix)})
    vals = [v for v in (_last_fifth(history, k) for k in keys) if v is not None]
    return statistics.mean(vals) if vals else None


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def _mean_two(h: list[dict], a: str, b: str) -> float | None:
    vals = [v for v in (_last_fifth(h, a), _last_fifth(h, b)) if v is not None]
    return statistics.mean(vals) if vals else None


INSTRUMENTS = (
    ("gamma V_ref(s') std / R std", lambda h: _ratio(_mean_over_steps(h, "vref_std_"), _mean_over_steps(h, "return_std_"))),
    ("collision signal (share of groups)", lambda h: _mean_over_steps(h, "collision_signal_")),
    ("collision signal steps 5-6", lambda h: _mean_two(h, "collision_signal_step5", "collision_signal_step6")),
    ("corr(A_ADCGS, A_PGGS)", lambda h: _last_fifth(h, "adv_corr_pggs")),
    ("sigma at floor (share)", lambda h: _last_fifth(h, "sigma_floor_share")),
    ("sigma mean", lambda h: _mean_over_steps(h, "sigma_step")),
    ("WM error, IL tokens", lambda h: _last_fifth(h, "wm_error_il")),
    ("WM error, RL tokens", lambda h: _last_fifth(h, "wm_error_rl")),
)


def _instrument(f):
    return lambda r: f(r.get("diagnostics") or [])


def instruments_table(results: list[dict]) -> list[str]:
    """The instruments per row: each run's mean over its last 20 % of iterations, mean ± std over seeds."""
    lines = ["| row | " + " | ".join(k for k, _ in INSTRUMENTS) + " |", "|" + "---|" * (1 + len(INSTRUMENTS))]
    n = 0
    for name in names(results):
        runs = [r for r in runs_of(results, name) if r.get("diagnostics")]
        if not runs or not any("sigma_floor_share" in h for r in runs for h in r["diagnostics"]):
            continue
        lines.append(f"| {name} | " + " | ".join(agg(seed_values(runs, name, _instrument(f))) for _, f in INSTRUMENTS) + " |")
        n += 1
    return lines if n else []


def exchanges_table(results: list[dict]) -> list[str]:
    """What reached the deployed (IL) actor: per run, the exchanges the RL actor won, and the IL
    actor's held-out score change at each exchange that wrote into it."""
    lines = ["| row | seed | comparisons | exchanges into the IL actor (RL won) | into the RL actor | IL held-out score change at those (sum) |",
             "|---|---|---|---|---|---|"]
    n = 0
    for r in results:
        hist = (r.get("competition") or {}).get("history") or []
        if not hist:
            continue
        into_il = [h for h in hist if h.get("exchanged") and h.get("winner") == "rl"]
        into_rl = [h for h in hist if h.get("exchanged") and h.get("winner") == "il"]
        change = [h["score_il_after"] - h["score_il"] for h in into_il if "score_il_after" in h]
        lines.append(f"| {r['name']} | {r['seed']} | {len(hist)} | {len(into_il)} | {len(into_rl)} | "
                     + (f"{sum(change):+.2f}" if change else "-") + " |")
        n += 1
    return lines if n else []


# ------------------------------------------------------------------ verdicts
def _criterion(doc: dict, row: str, base: str, c: dict) -> tuple[list[float], list[float] | None, float | None]:
    """A criterion's values: the row's seeds, and the baseline's seeds or the constant ``against``."""
    a = seed_values(doc["results"], row, c["value"])
    if "against" in c:
        try:
            return a, None, float(lookup(doc, c["against"]))
        except (KeyError, TypeError):
            return a, None, None
    return a, seed_values(doc["results"], base, c["value"]), None


def goal_comparisons(doc: dict) -> list[dict]:
    spec = doc["plan"].get("goal") or {}
    out = []
    for row in spec.get("rows", []):
        for c in spec.get("criteria", []):
            a, b, const = _criterion(doc, row, spec["baseline"], c)
            out.append(comparison(f"goal|{row}|{c['label']}", a, b, const))
    return out


def world_line(doc: dict) -> str:
    """The test world, where it was tested, and what the plan's choices record of it."""
    plan = doc["plan"]
    tw = plan.get("test_world", {})
    return (f"Test world `{tw.get('dataroot')}` (the preset with seed {tw.get('seed', 1)}; open loop on its split "
            f"`{tw.get('split', 'all')}`, closed loop on `{(plan.get('sim') or {}).get('scenes', 'val')}`). "
            + statement(plan, "test_world"))


def goal(doc: dict, ctx: dict) -> list[str]:
    """``## The goal``: each criterion of ``goal.criteria`` for each row of ``goal.rows`` against
    ``goal.baseline`` (a table), then whether each row meets them all."""
    spec, results, alpha = doc["plan"].get("goal"), doc["results"], ctx["alpha"]
    if not spec or not runs_of(results, spec["baseline"]):
        return []
    base, chosen = spec["baseline"], chosen_rows(doc["plan"], "test_world")
    rows, summary, passed = [], [], []
    for row in (r for r in spec["rows"] if runs_of(results, r)):
        n_met = 0
        for c in spec["criteria"]:
            a, b, const = _criterion(doc, row, base, c)
            test = ctx["tests"].get(f"goal|{row}|{c['label']}")
            good = test is not None and met(test, c["want"], alpha)
            n_met += good
            other = agg(b) if b is not None else ("n/a" if const is None else f"{const:.3f}")
            rows.append([row, c["label"], c["want"], agg(a), other, *(cells(test) if test else ["not measured"] * 3),
                         "met" if good else "not met"])
        ok = n_met == len(spec["criteria"])
        passed += [row] if ok else []
        note = "; made by a choice that read the test world" if row in chosen else ""
        summary.append(f"- {row}: goal **{'met' if ok else 'not met'}** ({n_met} of {len(spec['criteria'])} criteria met{note}).")
    if not rows:
        return []
    rule = (f"A criterion that wants lower (higher) is met when the row's seed mean is lower (higher) and its "
            f"Holm-adjusted p is below {alpha:g}; one that wants not higher (not lower) is met unless the row is "
            "significantly higher (lower).")
    head = ["row", "criterion", "wanted", "row (deployed IL actor)", base, *columns(len(ctx["tests"])), "criterion met"]
    return [f"## The goal: the deployed actor against {base} on the test world", "", world_line(doc), "", rule, "",
            *table(head, rows), "", *summary, "- Rows that meet the goal: " + (", ".join(passed) if passed else "none") + ".", ""]


def control_comparisons(doc: dict) -> list[dict]:
    spec, results = doc["plan"].get("controls") or {}, doc["results"]
    return [comparison(f"controls|{p['row']}|{p['control']}|{v['label']}", seed_values(results, p["row"], v["value"]),
                       seed_values(results, p["control"], v["value"]))
            for p in spec.get("pairs", []) for v in spec["values"]]


def controls(doc: dict, ctx: dict) -> list[str]:
    """``## Controls``: for each of ``controls.pairs``, what the control changes (from the plan's
    runs) and whether the plan declares it confounded; then each value, row against control."""
    spec, results, alpha = doc["plan"].get("controls"), doc["results"], ctx["alpha"]
    pairs, rows = [], []
    for p in (spec or {}).get("pairs", []):
        row, ctl = p["row"], p["control"]
        if not (runs_of(results, row) and runs_of(results, ctl)):
            continue
        diff = changes(doc["plan"], ctl, row)
        head = f"- **{ctl}** is the control of **{row}**; it changes {len(diff)} thing{'s' * (len(diff) != 1)}: `" + "`, `".join(diff) + "`."
        pairs.append(head + (f" **Confounded** (the plan says): {' '.join(str(p['confounded']).split())}" if p.get("confounded") else ""))
        for v in spec["values"]:
            test = ctx["tests"].get(f"controls|{row}|{ctl}|{v['label']}")
            vals = [agg(seed_values(results, n, v["value"])) for n in (row, ctl)]
            rows.append([row, ctl, v["label"], *vals, *(cells(test) + [judge(test, alpha)] if test else ["not measured"] * 4)])
    if not rows:
        return []
    head = ["row", "control", "value", "row's", "control's", *columns(len(ctx["tests"])), "verdict"]
    return ["## Controls", "", "Each row against its control (the plan's `controls`); what a control changes is read from "
            "the plan's runs.", "", *pairs, "", *table(head, rows), ""]


def _mechanism_gets(spec: dict) -> list[tuple[str, object]]:
    return [(v["label"], v["value"]) for v in spec["values"]] + [(label, _instrument(f)) for label, f in INSTRUMENTS]


def mechanism_comparisons(doc: dict) -> list[dict]:
    spec, results = doc["plan"].get("mechanisms") or {}, doc["results"]
    return [comparison(f"mechanisms|{row}|{label}", seed_values(results, row, g), seed_values(results, spec["against"], g))
            for row in spec.get("rows", []) for label, g in _mechanism_gets(spec)]


def mechanisms(doc: dict, ctx: dict) -> list[str]:
    """``## Each mechanism alone``: each row of ``mechanisms.rows`` against ``mechanisms.against``:
    what it changes (from the plan's runs), then each value and each instrument (a table)."""
    spec, results = doc["plan"].get("mechanisms"), doc["results"]
    if not spec or not runs_of(results, spec["against"]):
        return []
    base, alpha, changed, rows = spec["against"], ctx["alpha"], [], []
    for row in (r for r in spec["rows"] if runs_of(results, r)):
        changed.append(f"- **{row}**: `{' '.join(changes(doc['plan'], row, base)) or 'no change'}`")
        for label, g in _mechanism_gets(spec):
            test = ctx["tests"].get(f"mechanisms|{row}|{label}")
            if test is not None:
                rows.append([row, label, agg(seed_values(results, base, g)), agg(seed_values(results, row, g)),
                             *cells(test), judge(test, alpha)])
    if not changed:
        return []
    head = ["row", "value", base, "row's", *columns(len(ctx["tests"])), "verdict"]
    return [f"## Each mechanism alone (against {base}, test world)", "",
            f"Each row against {base}, whose options it changes (read from the plan's runs); the instruments are "
            "each run's mean over its last 20 % of iterations.", "", *changed, "", *table(head, rows), ""]


# ------------------------------------------------------------------ the table sections
def open_loop_section(doc: dict, ctx: dict) -> list[str]:
    if not any(r.get("test_world") for r in doc["results"]):
        return []
    return ["## Open loop on the test world", "", world_line(doc), "", *open_loop_table(doc["results"]), ""]


def closed_loop_section(doc: dict, ctx: dict) -> list[str]:
    if not any(r.get("sim") for r in doc["results"]):
        return []
    return ["## Closed loop on the test world (coirl sim, deployed actor)", "",
            *closed_loop_table(doc["results"], doc.get("test_world_baselines") or {}), ""]


def instruments_section(doc: dict, ctx: dict) -> list[str]:
    inst = instruments_table(doc["results"])
    return ["## Instruments (last 20 % of each run)", "",
            "coirl/rl/instruments.py: what the z-scored advantage can carry. A V_ref / R std ratio near 0 "
            "means the dreaming critic's term barely varies within a group; a correlation near 1 means ADCGS "
            "ranks a group's samples as the plain return does.", "", *inst, ""] if inst else []


def exchanges_section(doc: dict, ctx: dict) -> list[str]:
    exc = exchanges_table(doc["results"])
    return ["## What reaches the deployed actor", "", *exc, ""] if exc else []
