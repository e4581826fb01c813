"""The RL side's sections of a results document (issue 24), from results.json.

For a plan with a ``test_world`` (and an ``rl_report`` key naming its rows): open loop and closed
loop on the world the training never saw, the instruments of :mod:`coirl.rl.instruments` over the
last 20 % of each run, what each competition did to the deployed actor, and the goal's verdict:
a row's deployed actor against the baseline's on Col avg (lower), L2 avg (no worse), PDMS
(higher), at-fault collisions (fewer), and PDMS above constant velocity's, each by more than the
larger seed standard deviation. Every number is computed here from the JSON.
"""

from __future__ import annotations

import math
import statistics

from coirl.experiments_report import ACTOR_LABEL, agg, seed_gap

PAIRS = ("12", "34", "56")
SIM_KEYS = (("PDMS", "pdms"), ("NC", "nc"), ("DAC", "dac"), ("EP", "ep"), ("collisions", "collisions"),
            ("at fault", "at_fault_collisions"))


def _runs(results: list[dict], name: str) -> list[dict]:
    return [r for r in results if r["name"] == name]


def _vals(runs: list[dict], get) -> list[float]:
    out = []
    for r in runs:
        try:
            v = get(r)
        except (KeyError, TypeError):
            continue
        if v is not None and not (isinstance(v, float) and math.isnan(v)):
            out.append(float(v))
    return out


def names(results: list[dict]) -> list[str]:
    return list(dict.fromkeys(r["name"] for r in results))


def open_loop_table(results: list[dict]) -> list[str]:
    """Both actors on the test world: L2 and Col avg, and Col per step pair; mean ± std over seeds."""
    head = ("| row | actor | L2 avg (m) | Col avg (%) | " + " | ".join(f"Col steps {p[0]}-{p[1]}" for p in PAIRS)
            + " | " + " | ".join(f"L2 steps {p[0]}-{p[1]}" for p in PAIRS) + " |")
    lines = [head, "|" + "---|" * (4 + 2 * len(PAIRS))]
    for name in names(results):
        runs = [r for r in _runs(results, name) if r.get("test_world")]
        actors = [a for a in ("il", "rl", "const_vel") if any(a in r["test_world"] for r in runs)]
        for actor in actors:
            if actor == "const_vel" and name != names(results)[0]:
                continue  # constant velocity once (the same world for every row)
            cells = [agg(_vals(runs, lambda r, k=k: r["test_world"][actor][k])) for k in ("L2_avg", "Col_avg")]
            cells += [agg(_vals(runs, lambda r, p=p: r["test_world"][actor][f"Col_steps{p}"])) for p in PAIRS]
            cells += [agg(_vals(runs, lambda r, p=p: r["test_world"][actor][f"L2_steps{p}"])) for p in PAIRS]
            label = ACTOR_LABEL.get(actor, "constant velocity")
            lines.append(f"| {name if actor != 'const_vel' else 'baseline'} | {label} | " + " | ".join(cells) + " |")
    return lines


def closed_loop_table(results: list[dict], baselines: dict) -> list[str]:
    """The deployed actor in coirl sim on the test world; constant velocity and the expert once."""
    lines = ["| row | " + " | ".join(k for k, _ in SIM_KEYS) + " |", "|" + "---|" * (1 + len(SIM_KEYS))]
    for name in names(results):
        runs = [r for r in _runs(results, name) if r.get("sim")]
        if runs:
            lines.append(f"| {name} | " + " | ".join(agg(_vals(runs, lambda r, k=k: r["sim"][k])) for _, k in SIM_KEYS) + " |")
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


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def _mean_two(h: list[dict], a: str, b: str) -> float | None:
    vals = [v for v in (_last_fifth(h, a), _last_fifth(h, b)) if v is not None]
    return statistics.mean(vals) if vals else None


def instruments_table(results: list[dict]) -> list[str]:
    """The instruments per row: each run's mean over its last 20 % of iterations, mean ± std over seeds."""
    lines = ["| row | " + " | ".join(k for k, _ in INSTRUMENTS) + " |", "|" + "---|" * (1 + len(INSTRUMENTS))]
    n = 0
    for name in names(results):
        runs = [r for r in _runs(results, name) if r.get("diagnostics")]
        if not runs or not any("sigma_floor_share" in h for r in runs for h in r["diagnostics"]):
            continue
        lines.append(f"| {name} | " + " | ".join(agg(_vals(runs, lambda r, f=f: f(r["diagnostics"]))) for _, f in INSTRUMENTS) + " |")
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


def _goal_parts(results: list[dict], row: str, base: str, cv_pdms: float | None) -> tuple[list[str], bool]:
    def tw(name, key):
        return _vals(_runs(results, name), lambda r: r["test_world"]["il"][key])

    def sim(name, key):
        return _vals(_runs(results, name), lambda r: r["sim"][key])

    parts, ok = [], True
    for label, m, b, better in (("Col avg", tw(row, "Col_avg"), tw(base, "Col_avg"), "lower"),
                                ("L2 avg", tw(row, "L2_avg"), tw(base, "L2_avg"), "no worse"),
                                ("PDMS", sim(row, "pdms"), sim(base, "pdms"), "higher"),
                                ("at-fault collisions", sim(row, "at_fault_collisions"),
                                 sim(base, "at_fault_collisions"), "fewer")):
        if not m or not b:
            parts.append(f"{label}: not measured")
            ok = False
            continue
        d, spread = seed_gap(m, b)
        if better == "no worse":
            met = d <= spread
        elif better == "higher":
            met = d > spread
        else:
            met = d < -spread
        ok &= met
        parts.append(f"{label} {agg(m)} vs {agg(b)}: {'met' if met else 'not met'} ({better}, by {abs(d):.3f} "
                     f"against a spread of {spread:.3f})")
    pdms = sim(row, "pdms")
    if cv_pdms is not None and pdms:
        met = statistics.mean(pdms) - (statistics.stdev(pdms) if len(pdms) > 1 else 0.0) > cv_pdms
        ok &= met
        parts.append(f"PDMS above constant velocity's {cv_pdms:.3f}: {'met' if met else 'not met'}")
    return parts, ok


def goal(doc: dict) -> list[str]:
    """The goal's verdict per row of ``rl_report.goal_rows`` against ``rl_report.baseline``."""
    spec = doc["plan"].get("rl_report") or {}
    results, base = doc["results"], spec.get("baseline")
    cv = (doc.get("test_world_baselines") or {}).get("cv") or {}
    lines, met = [], []
    for row in spec.get("goal_rows", []):
        if not _runs(results, row) or not _runs(results, base):
            continue
        parts, ok = _goal_parts(results, row, base, cv.get("pdms"))
        lines.append(f"- {row} (deployed IL actor) vs {base}: " + "; ".join(parts) + f". **Goal {'met' if ok else 'not met'}.**")
        if ok:
            met.append(row)
    if lines:
        lines.append("- Rows that meet the goal: " + (", ".join(met) if met else "none") + ".")
    return lines


def control(doc: dict) -> list[str]:
    """The second-imitator controls: each ``{rl, imitator}`` pair of ``rl_report.control`` (one pair
    or a list) sets an acting competition with a policy-gradient RL actor against the same
    competition with an RL actor that only imitates (no RL information)."""
    spec = (doc["plan"].get("rl_report") or {}).get("control") or []
    results = doc["results"]
    out = []
    for pair in [spec] if isinstance(spec, dict) else spec:
        rl, im = pair.get("rl"), pair.get("imitator")
        if not (rl and im and _runs(results, rl) and _runs(results, im)):
            continue
        for label, get in (("test-world Col avg (IL)", lambda r: r["test_world"]["il"]["Col_avg"]),
                           ("test-world L2 avg (IL)", lambda r: r["test_world"]["il"]["L2_avg"]),
                           ("PDMS", lambda r: r["sim"]["pdms"])):
            a, b = _vals(_runs(results, rl), get), _vals(_runs(results, im), get)
            if a and b:
                d, spread = seed_gap(a, b)
                out.append(f"- {label}: {rl} {agg(a)} vs {im} {agg(b)}: "
                           + ("within seed spread" if abs(d) <= spread else f"differs by {d:+.3f} (spread {spread:.3f})"))
    return out

def _compare(a: list[float], b: list[float]) -> str:
    """``a`` against ``b`` over seeds: the difference of the means, or "within seed spread"."""
    if not a or not b:
        return "not measured"
    d, spread = seed_gap(a, b)
    return f"{agg(a)} vs {agg(b)}: " + ("within seed spread" if abs(d) <= spread
                                       else f"{'higher' if d > 0 else 'lower'} by {abs(d):.3f} (spread {spread:.3f})")


def _args(run: dict) -> list[str]:
    return list(((run.get("spec") or {}).get("run") or {}).get("args") or [])


def mechanisms(doc: dict) -> list[str]:
    """Each mechanism row of ``rl_report.mechanisms`` against the observer row: what it changed (its
    arguments beyond the observer's), the RL actor's test-world Col avg, Col at steps 5-6 and L2 avg,
    and every instrument whose seed means moved by more than the seed spread (before -> after)."""
    spec = doc["plan"].get("rl_report") or {}
    results, base = doc["results"], spec.get("observer")
    base_runs = _runs(results, base)
    if not base_runs:
        return []
    lines = []
    for row in spec.get("mechanisms", []):
        runs = _runs(results, row)
        if not runs:
            continue
        changed = [a for a in _args(runs[0]) if a not in _args(base_runs[0])]
        parts = []
        for label, key in (("RL actor Col avg", "Col_avg"), ("Col steps 5-6", "Col_steps56"), ("L2 avg", "L2_avg")):
            get = (lambda r, k=key: r["test_world"]["rl"][k])
            parts.append(f"{label} {_compare(_vals(runs, get), _vals(base_runs, get))}")
        moved = []
        for label, f in INSTRUMENTS:
            a = _vals(runs, lambda r, f=f: f(r.get("diagnostics") or []))
            b = _vals(base_runs, lambda r, f=f: f(r.get("diagnostics") or []))
            text = _compare(a, b)
            if a and b and "within" not in text:
                moved.append(f"{label} {agg(b)} -> {agg(a)}")
        lines.append(f"- **{row}** (`{' '.join(changed) or 'no argument'}`): " + "; ".join(parts)
                     + ". Instruments moved beyond the spread: " + ("; ".join(moved) if moved else "none") + ".")
    return lines


def sections(doc: dict) -> list[str]:
    """The RL sections (empty for a plan without a test world)."""
    results = doc["results"]
    if not any(r.get("test_world") for r in results):
        return []
    tw = doc["plan"].get("test_world", {})
    lines = ["## The goal: the deployed actor against LAW on the test world", "",
             f"Test world `{tw.get('dataroot')}` (the preset with seed {tw.get('seed', 1)}; open loop on its split "
             f"`{tw.get('split', 'all')}`, closed loop on `{(doc['plan'].get('sim') or {}).get('scenes', 'val')}`); "
             "never used for a choice. A criterion is met when the seed means differ by more than the larger seed std.",
             "", *goal(doc), ""]
    ctl = control(doc)
    if ctl:
        lines += ["## RL's information or a second network?", "", *ctl, ""]
    lines += ["## Open loop on the test world", "", *open_loop_table(results), ""]
    lines += ["## Closed loop on the test world (coirl sim, deployed actor)", "",
              *closed_loop_table(results, doc.get("test_world_baselines") or {}), ""]
    inst = instruments_table(results)
    if inst:
        lines += ["## Instruments (last 20 % of each run)", "",
                  "coirl/rl/instruments.py: what the z-scored advantage can carry. A V_ref / R std ratio near 0 "
                  "means the dreaming critic's term barely varies within a group; a correlation near 1 means ADCGS "
                  "ranks a group's samples as the plain return does.", "", *inst, ""]
    mech = mechanisms(doc)
    if mech:
        lines += [f"## Each mechanism alone (against {(doc['plan'].get('rl_report') or {}).get('observer')}, test world)", "",
                  "The observer row scores but never exchanges, so its RL actor shows what RL learns by itself. "
                  "Each mechanism row changes one thing on top of it.", "", *mech, ""]
    exc = exchanges_table(results)
    if exc:
        lines += ["## What reaches the deployed actor", "", *exc, ""]
    return lines
