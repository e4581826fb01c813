"""The closed-loop goal of issue 31 and its measured account: sections of a ladder document.

Declared under the plan's ``ladder``::

    ladder:
      goal:                                    # judged on the final world, once --final has run
        - {label: cameras, candidate: camera combination H2 pdm, law: camera LAW}   # ceiling: expert_tracked
      controls:                                # each RL row beside its one-change control
        - {row: camera combination H2 pdm, control: camera combination H2 pdm control}

**The goal** (``ladder_goal``), per entry, on the final world (closed loop, every seed):

1. the candidate closes at least half of the PDMS gap between LAW and the ceiling (the tracked
   expert): ``PDMS_cand >= PDMS_LAW + (PDMS_ceiling - PDMS_LAW) / 2``, means over seeds;
2. it beats LAW: the exact permutation test over seeds of the per-seed mean PDMS, Holm-corrected
   together with every other comparison of the document, adjusted p below ``alpha``, higher;
3. its open-loop L2 (the deployed actor's ``L2_avg`` on the training world's test table,
   ``actor`` default ``il``) is no worse than LAW's by more than LAW's seed standard deviation.

Before ``--final`` the section says so and makes no comparison (the development world is for
choices, not for the goal).

**The account** (``ladder_account``), on the development world, descriptive (mean ± std over the
seeds both rows share, no test, so the family of the document is not enlarged): what the RL
gradient moved, ``row - control`` per seed, in the closed-loop metrics, the open-loop table and
the RL instruments of the last quarter of training (:mod:`coirl.rl.instruments`), and how far
the world model's multi-step predictions drift (``wm_chain_*``: error on the real transition,
gap after further imagined steps, a copy predictor's error for scale).
"""

from __future__ import annotations

import statistics

from coirl.config import UserError
from coirl.experiments.aggregate import agg, runs_of
from coirl.experiments.ladder_report import CEILING, label, per_seed_scenes, seed_means
from coirl.experiments.verdicts import cells, columns, comparison, table

CLOSED = (("pdms", "PDMS"), ("nc", "NC"), ("dac", "DAC"), ("ep", "EP"), ("ttc", "TTC"))
OPEN = (("il", "L2_avg", "IL L2"), ("il", "Col_avg", "IL Col"), ("rl", "L2_avg", "RL L2"), ("rl", "Col_avg", "RL Col"))
INSTRUMENTS = (("reward_mean", "reward"), ("advantage_abs", "abs advantage"), ("il_rl_gap", "IL-RL gap"),
               ("sigma_mean_rl", "sigma"), ("wm_error_rl", "WM error (RL)"))
DRIFT = (("wm_chain_copy_error", "copy predictor"), ("wm_chain_error_step1", "step 1 (real)"),
         ("wm_chain_gap_step2", "gap, step 2"), ("wm_chain_gap_step3", "gap, step 3"), ("wm_chain_gap_step4", "gap, step 4"))


def _spec(plan: dict) -> dict:
    return plan.get("ladder") or {}


def validate(path: str, plan: dict) -> None:
    """UserError naming the file and field: goal or control rows that are not runs (or, for a
    goal's ceiling, a sim baseline), a goal without a label, an actor other than il / rl."""
    spec = _spec(plan)
    runs = {r["name"] for r in plan["runs"]}
    baselines = set((plan.get("sim") or {}).get("baselines", ("cv", "expert")))
    for i, g in enumerate(spec.get("goal") or []):
        if not g.get("label"):
            raise UserError(f"{path}: ladder.goal[{i}]: needs a label")
        for side in ("candidate", "law"):
            if g.get(side) not in runs:
                raise UserError(f"{path}: ladder.goal[{i}].{side}: {g.get(side)!r} is not a run of the plan")
        if g.get("ceiling", CEILING) not in baselines | runs:
            raise UserError(f"{path}: ladder.goal[{i}].ceiling: {g.get('ceiling', CEILING)!r} is neither a run nor in "
                            f"sim.baselines {sorted(baselines)}")
        if g.get("actor", "il") not in ("il", "rl"):
            raise UserError(f"{path}: ladder.goal[{i}].actor: {g['actor']!r}, one of il, rl (the deployed actor)")
    for i, c in enumerate(spec.get("controls") or []):
        for side in ("row", "control"):
            if c.get(side) not in runs:
                raise UserError(f"{path}: ladder.controls[{i}].{side}: {c.get(side)!r} is not a run of the plan")


def _final_pdms(doc: dict, name: str) -> list[float]:
    return seed_means(per_seed_scenes(doc, name, "final"))


def goal_comparisons(doc: dict) -> list[dict]:
    """Each goal's candidate against its LAW on the final world (permutation over seeds); none
    before ``--final``."""
    if not doc.get("final"):
        return []
    return [comparison(f"ladder|goal|{g['label']}", _final_pdms(doc, g["candidate"]), _final_pdms(doc, g["law"]))
            for g in _spec(doc["plan"]).get("goal") or []]


def _open_l2(doc: dict, name: str, actor: str) -> list[float]:
    return [float(r["test"][actor]["L2_avg"]) for r in runs_of(doc["results"], name) if actor in (r.get("test") or {})]


def goal_check(doc: dict, g: dict, test: dict | None, alpha: float) -> dict:
    """The three criteria of one goal entry (module docstring) from the final world's figures."""
    cand, law, top = (_final_pdms(doc, n) for n in (g["candidate"], g["law"], g.get("ceiling", CEILING)))
    pc, pl, pt = (statistics.mean(v) for v in (cand, law, top))
    target = pl + (pt - pl) / 2
    l2c, l2l = _open_l2(doc, g["candidate"], g.get("actor", "il")), _open_l2(doc, g["law"], "il")
    spread = statistics.stdev(l2l) if len(l2l) > 1 else 0.0
    l2_excess = statistics.mean(l2c) - statistics.mean(l2l)
    beats = test is not None and test["holm"] < alpha and test["diff"] > 0
    return {"cand": pc, "law": pl, "ceiling": pt, "target": target, "closed": (pc - pl) / (pt - pl) if pt != pl else 0.0,
            "half_gap": pc >= target, "beats": beats, "l2_cand": statistics.mean(l2c), "l2_law": statistics.mean(l2l),
            "l2_spread": spread, "l2_ok": l2_excess <= spread, "met": pc >= target and beats and l2_excess <= spread,
            "seeds": len(cand)}


def goal_section(doc: dict, ctx: dict) -> list[str]:
    """``## The goal on the final world``: each entry's three criteria, the test, and by how much
    it was missed; before ``--final`` one sentence saying that it has not been judged."""
    goals = _spec(doc["plan"]).get("goal") or []
    if not goals:
        return []
    fw = doc["plan"].get("final_world") or {}
    if not doc.get("final"):
        return ["## The goal on the final world", "",
                f"Not judged: the final world `{fw.get('dataroot')}` has not been driven (`coirl experiments --final` "
                "drives it once every run has finished).", ""]
    alpha, m = ctx["alpha"], len(ctx["tests"])
    rows, said = [], []
    for g in goals:
        test = ctx["tests"].get(f"ladder|goal|{g['label']}")
        c = goal_check(doc, g, test, alpha)
        rows.append([g["label"], label(g["candidate"]), f"{c['cand']:.3f}", f"{c['law']:.3f}", f"{c['ceiling']:.3f}",
                     f"{c['target']:.3f}", f"{c['closed'] * 100:.0f} %", *(cells(test) if test else ["", "", ""]),
                     f"{c['l2_cand']:.3f} vs {c['l2_law']:.3f} (+{c['l2_spread']:.3f})",
                     "met" if c["met"] else "not met"])
        misses = []
        if not c["half_gap"]:
            misses.append(f"it closes {c['closed'] * 100:.0f} % of the gap, not half: {c['target'] - c['cand']:.3f} PDMS "
                          f"short of the target {c['target']:.3f}")
        if not c["beats"] and test is not None and test["holm"] < alpha and test["diff"] < 0:
            misses.append(f"it scores significantly below {label(g['law'])} after the correction (Holm p = "
                          f"{test['holm']:.3f}, difference {test['diff']:+.3f})")
        elif not c["beats"]:
            misses.append("it does not beat " + label(g["law"]) + (
                f" after the correction (Holm p = {test['holm']:.3f}, difference {test['diff']:+.3f})" if test else ""))
        if not c["l2_ok"]:
            misses.append(f"its open-loop L2 exceeds {label(g['law'])}'s by {c['l2_cand'] - c['l2_law']:.3f} m, more than "
                          f"the seed spread {c['l2_spread']:.3f}")
        said.append(f"- {g['label']}: {label(g['candidate'])} scores {c['cand']:.3f} PDMS on the final world against "
                    f"{label(g['law'])}'s {c['law']:.3f} and the ceiling's {c['ceiling']:.3f}; the goal is "
                    + ("met." if c["met"] else "not met: " + "; ".join(misses) + "."))
    return ["## The goal on the final world", "",
            f"Closed loop on `{doc['final']['dataroot']}` (seed {doc['final']['seed']}), the world driven once by `--final`. "
            "Target: LAW's PDMS plus half its gap to the ceiling (the tracked expert). Test: the exact permutation over "
            f"seeds of the per-seed mean PDMS, candidate - LAW, Holm over all {m} comparisons of this document. Open-loop "
            "L2: the deployed actor on the training world's test table against LAW's, with LAW's seed std in brackets "
            "(the allowed excess).", "",
            *table(["goal", "candidate", "PDMS", "LAW", "ceiling", "target", "gap closed", *columns(m),
                    "open-loop L2 (m)", "verdict"], rows), "", *said, ""]


def sig(values: list[float]) -> str:
    """``mean ± std`` to 3 significant digits (latent errors span orders of magnitude); ``n/a`` for none."""
    if not values:
        return "n/a"
    if len(values) == 1:
        return f"{values[0]:.3g}"
    return f"{statistics.mean(values):.3g} ± {statistics.stdev(values):.2g}"


def _by_seed(doc: dict, name: str, get) -> dict[int, float]:
    out = {}
    for r in runs_of(doc["results"], name):
        try:
            v = get(r)
        except (KeyError, TypeError, ValueError, statistics.StatisticsError):
            continue
        if v is not None:
            out[r["seed"]] = float(v)
    return out


def _late(history: list[dict], key: str) -> float | None:
    """The mean of ``key`` over the last quarter of a run's diagnostics history (None: never logged)."""
    vals = [h[key] for h in history if h.get(key) is not None]
    return statistics.mean(vals[len(vals) * 3 // 4:]) if vals else None


def _instrument(key: str):
    """A result -> its instrument ``key`` late in training (:func:`_late`)."""
    return lambda r: _late(r.get("diagnostics") or [], key)


def _getters() -> list[tuple[str, object]]:
    """(column label, result -> value) of the account's table: closed loop, open loop, instruments."""
    get = [(lab, (lambda k: lambda r: statistics.mean(seed_means([r["sim"]["per_scene"]], k)))(k)) for k, lab in CLOSED]
    get += [(lab, (lambda a, k: lambda r: r["test"][a][k])(a, k)) for a, k, lab in OPEN]
    get += [(lab, _instrument(k)) for k, lab in INSTRUMENTS]
    return get


def account_section(doc: dict, ctx: dict) -> list[str]:
    """``## What the RL gradient moved`` (each row against its control, per shared seed) and
    ``## How far the world model drifts`` (every row that logged ``wm_chain_*``)."""
    spec = _spec(doc["plan"])
    lines: list[str] = []
    body, getters = [], _getters()
    for c in spec.get("controls") or []:
        cells_ = []
        for _, get in getters:
            a, b = _by_seed(doc, c["row"], get), _by_seed(doc, c["control"], get)
            cells_.append(agg([a[s] - b[s] for s in sorted(set(a) & set(b))]))
        body.append([label(c["row"]), *cells_])
    if body:
        lines += ["## What the RL gradient moved", "",
                  "Each RL row minus its control (the same configuration with `model.policy_gradient false`: the actor "
                  "term weighted 0, everything else kept), per training seed, mean ± std over the seeds both have; "
                  "closed loop on the development world, open loop on the training world's test table, instruments "
                  "averaged over the last quarter of training. Descriptive: no test, not in the document's family.", "",
                  *table(["row", *(lab for lab, _ in getters)], body), ""]
    drift = []
    for name in dict.fromkeys(r["name"] for r in doc["results"]):
        per = {k: _by_seed(doc, name, _instrument(k)) for k, _ in DRIFT}
        if not any(per[k] for k, _ in DRIFT[2:]):
            continue  # H = 1: no chain to drift along
        step1, copy = per["wm_chain_error_step1"], per["wm_chain_copy_error"]
        ratio = [step1[s] / copy[s] for s in sorted(set(step1) & set(copy)) if copy[s] > 0]
        gaps = [per["wm_chain_gap_step2"][s] / step1[s] for s in sorted(set(step1) & set(per["wm_chain_gap_step2"]))
                if step1[s] > 0]
        drift.append([label(name), *(sig(list(per[k].values())) for k, _ in DRIFT), sig(ratio), sig(gaps)])
    if drift:
        lines += ["## How far the world model drifts", "",
                  "Mean squared error in the latent, over the last quarter of training (mean ± std over seeds), on the "
                  "IL actor's imagined chains (coirl/rl/instruments.py::world_model_drift): *step 1*, the prediction "
                  "of the real next frame; *gap, step k*, how far imagining from an imagined state lies from imagining "
                  "from the real one after k - 1 further steps; the copy predictor (the last frame as the next) for "
                  "scale. *Step 1 / copy*: below 1, the world model predicts the next frame better than copying the "
                  "last; *gap 2 / step 1*: the second step's gap as a share of the first step's error (per seed).", "",
                  *table(["row", *(lab for _, lab in DRIFT), "step 1 / copy", "gap 2 / step 1"], drift), ""]
    return lines
