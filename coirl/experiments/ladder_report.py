"""The ladder's sections of a results document (issue 30): closed-loop rows from the expert to the
camera planner, their failure taxonomy, the comparisons that say where driving is lost, and the
diagnostic runs of one row. Declared by the plan::

    ladder:
      rows: [expert, expert_tracked, blind, privileged LAW, camera LAW, cv]   # runs or sim baselines
      comparisons:                       # judged with the document's other verdicts (Holm)
        - {label: what perception costs, a: privileged LAW, b: camera LAW}
        - {label: what training on logged states costs, a: expert_tracked, b: privileged LAW}
      decomposition: {ceiling: expert_tracked, middle: privileged LAW, floor: camera LAW}
      diagnostics:                       # coirl sim of one row's checkpoints with other options
        row: camera LAW
        seeds: [0, 1]                    # default: the plan's
        variants:
          - {name: oracle command, args: [--command, log]}

A row is a run of the plan (one ``coirl sim`` per seed, ``result["sim"]["per_scene"]``) or a sim
baseline of ``sim.baselines`` (``expert``, ``expert_tracked``, ``cv``, ``mean``: one
deterministic run, ``doc["test_world_baselines"]``). Means and 95 % intervals are
:func:`coirl.sim.benchmark.benchmark`'s (two-level bootstrap over seeds and scenes).

**Tests.** Two trained rows: the exact permutation test over seeds of the per-seed mean PDMS.
A trained row against a baseline (or two baselines): the paired sign-flip test over the scenes
(each scene's PDMS averaged over the row's seeds, against the baseline's on that scene;
:func:`coirl.experiments.stats.paired_sign_flip_p`), since a deterministic baseline has no seed
spread. A diagnostic against its row: the same paired test over scenes (the same checkpoints
driven two ways). All are corrected together with the document's other verdicts.

**Share of the PDMS loss a diagnostic removes**, per seed: ``(PDMS_variant - PDMS_row) /
(PDMS_tracked_expert - PDMS_row)``, the seed's own row PDMS and the tracked expert's (the
benchmark's ceiling: the log through the same tracker); reported as mean ± std over seeds.
"""

from __future__ import annotations

import statistics

import numpy as np

from coirl.config import UserError
from coirl.experiments.aggregate import agg, runs_of
from coirl.experiments.verdicts import cells, columns, comparison, judge, table

BASELINE_LABELS = {"expert": "expert (replay)", "expert_tracked": "tracked expert", "cv": "constant velocity",
                   "mean": "mean per command"}
METRICS = (("pdms", "PDMS"), ("nc", "NC"), ("dac", "DAC"), ("ep", "EP"), ("ttc", "TTC"), ("comfort", "C"))
TAXONOMY_LABELS = (("collision_leader", "leader"), ("collision_crossing_or_cut_in", "crossing / cut-in"),
                   ("collision_pedestrian", "pedestrian"), ("collision_static", "static"),
                   ("offroad_curve", "off-road, curve"), ("offroad_straight", "off-road, straight"),
                   ("stalled", "stalled"))
CEILING = "expert_tracked"


def _spec(plan: dict) -> dict:
    return plan.get("ladder") or {}


def label(name: str) -> str:
    return BASELINE_LABELS.get(name, name)


def validate(path: str, plan: dict) -> None:
    """UserError naming the file and field: a ladder row that is neither a run nor a sim
    baseline, a comparison of unknown rows, a diagnostic row that is not a run, a variant
    without a name or with repeated names, diagnostic seeds outside the plan's."""
    spec = _spec(plan)
    if not spec:
        return
    runs = {r["name"] for r in plan["runs"]}
    baselines = set((plan.get("sim") or {}).get("baselines", ("cv", "expert")))
    known = runs | baselines
    for i, name in enumerate(spec.get("rows") or []):
        if name not in known:
            raise UserError(f"{path}: ladder.rows[{i}]: {name!r} is neither a run of the plan nor a sim baseline "
                            f"(sim.baselines: {sorted(baselines)})")
    for i, c in enumerate(spec.get("comparisons") or []):
        for side in ("a", "b"):
            if c.get(side) not in known:
                raise UserError(f"{path}: ladder.comparisons[{i}].{side}: {c.get(side)!r} is neither a run nor a sim baseline")
        if not c.get("label"):
            raise UserError(f"{path}: ladder.comparisons[{i}]: needs a label")
    dec = spec.get("decomposition")
    if dec is not None:
        for k in ("ceiling", "middle", "floor"):
            if (dec or {}).get(k) not in known:
                raise UserError(f"{path}: ladder.decomposition.{k}: {(dec or {}).get(k)!r} is neither a run nor a sim baseline")
    diag = spec.get("diagnostics")
    if diag:
        if diag.get("row") not in runs:
            raise UserError(f"{path}: ladder.diagnostics.row: {diag.get('row')!r} is not a run of the plan")
        if not set(diag.get("seeds", plan["seeds"])) <= set(plan["seeds"]):
            raise UserError(f"{path}: ladder.diagnostics.seeds: {diag['seeds']} must be among the plan's {plan['seeds']}")
        names = [v.get("name") for v in diag.get("variants") or []]
        if not names or None in names or len(set(names)) != len(names):
            raise UserError(f"{path}: ladder.diagnostics.variants: each needs a unique name (and args)")
        if CEILING not in baselines:
            raise UserError(f"{path}: ladder.diagnostics: the share of the PDMS loss needs the tracked expert: "
                            f"add {CEILING} to sim.baselines")


def diagnostic_jobs(plan: dict) -> list[tuple[str, int, dict]]:
    """``(row, seed, variant)`` of every diagnostic run, seed-major."""
    diag = _spec(plan).get("diagnostics") or {}
    return [(diag["row"], seed, v) for seed in diag.get("seeds", plan["seeds"]) for v in diag.get("variants") or []]


WORLD_KEYS = {"dev": ("sim", "test_world_baselines"), "final": ("final_sim", "final_world_baselines")}


def per_seed_scenes(doc: dict, name: str, world: str = "dev") -> list[dict[str, dict]]:
    """Per seed ``{scene: metrics}`` of a row on the development world (``world`` "final": the
    final world of ``--final``): a run's sims, or the one run of a sim baseline."""
    run_key, base_key = WORLD_KEYS[world]
    base = (doc.get(base_key) or {}).get(name)
    if base is not None and not runs_of(doc["results"], name):
        return [base["per_scene"]] if base.get("per_scene") else []
    return [r[run_key]["per_scene"] for r in runs_of(doc["results"], name) if (r.get(run_key) or {}).get("per_scene")]


def scene_means(per_seed: list[dict[str, dict]], key: str = "pdms") -> dict[str, float]:
    """Each scene's ``key`` averaged over the seeds (the scenes every seed drove)."""
    scenes = sorted(set.intersection(*(set(s) for s in per_seed))) if per_seed else []
    return {sc: float(np.mean([s[sc][key] for s in per_seed])) for sc in scenes}


def seed_means(per_seed: list[dict[str, dict]], key: str = "pdms") -> list[float]:
    return [float(np.mean([m[key] for m in s.values()])) for s in per_seed]


def _is_trained(doc: dict, name: str) -> bool:
    return bool(runs_of(doc["results"], name))


def _pair(doc: dict, key: str, a: str, b: str) -> dict:
    """The comparison of rows ``a`` and ``b`` on PDMS (module docstring: seeds or paired scenes)."""
    sa, sb = per_seed_scenes(doc, a), per_seed_scenes(doc, b)
    if _is_trained(doc, a) and _is_trained(doc, b):
        return comparison(key, seed_means(sa), seed_means(sb))
    ma, mb = scene_means(sa), scene_means(sb)
    common = sorted(set(ma) & set(mb))
    return comparison(key, [ma[s] for s in common], [mb[s] for s in common], paired=True)


def _diag_runs(doc: dict, variant: str) -> list[dict]:
    return [d for d in doc.get("diagnostics") or [] if d["variant"]["name"] == variant and d.get("sim")]


def ladder_comparisons(doc: dict) -> list[dict]:
    """The plan's ladder comparisons and each diagnostic against its row (paired over scenes)."""
    spec = _spec(doc["plan"])
    out = [_pair(doc, f"ladder|{c['label']}", c["a"], c["b"]) for c in spec.get("comparisons") or []]
    diag = spec.get("diagnostics") or {}
    for v in diag.get("variants") or []:
        runs = _diag_runs(doc, v["name"])
        if not runs:
            continue
        seeds = [d["seed"] for d in runs]
        row = {r["seed"]: r["sim"]["per_scene"] for r in runs_of(doc["results"], diag["row"]) if r.get("sim")}
        mv = scene_means([d["sim"]["per_scene"] for d in runs])
        mr = scene_means([row[s] for s in seeds if s in row])
        common = sorted(set(mv) & set(mr))
        out.append(comparison(f"ladder|diagnostic|{v['name']}", [mv[s] for s in common], [mr[s] for s in common],
                              paired=True))
    return out


def _ci(m: dict) -> str:
    return f"{m['mean']:.3f} [{m['ci_low']:.3f}, {m['ci_high']:.3f}]"


def worlds_statement(doc: dict) -> str:
    """Which world gave which figures: the development world always; the final world's state."""
    plan = doc["plan"]
    tw, fw, final = plan.get("test_world") or {}, plan.get("final_world"), doc.get("final")
    what = "every figure of the ladder, its verdicts and the diagnostics" if doc.get("diagnostics") else \
        "every figure of the ladder and its verdicts"
    out = (f"The development world `{tw.get('dataroot')}` (seed {tw.get('seed')}) gave {what}; it is the world a "
           "plan's choices may read.")
    if not fw:
        return out + " The plan names no final world."
    if not final:
        return out + (f" The final world `{fw['dataroot']}` (seed {fw['seed']}) has not been driven: `coirl experiments "
                      "--final` drives it once every run has finished.")
    then = set(final.get("plan_rows") or [r["name"] for r in doc["results"]])  # the plan's rows when it was driven
    added = [n for n in dict.fromkeys(r["name"] for r in doc["results"]) if n not in then]  # in the plan's order
    n_then = sum(r["name"] in then for r in doc["results"])
    return out + (f" The final world `{final['dataroot']}` (seed {final['seed']}) was driven by `--final` on {final['date']}, "
                  f"after all {n_then} runs {'the plan then held ' if added else ''}had finished; it "
                  + ("existed before that call." if final["existed_before"] else "was generated by that call.")
                  + (f" The {len(doc['results']) - n_then} runs of the rows added to the plan since ({', '.join(added)}) "
                     "were trained after it and are not driven on it." if added else ""))


def ladder_section(doc: dict, ctx: dict, world: str = "dev") -> list[str]:
    """``## The ladder``: each row's closed-loop metrics with intervals, and its failure taxonomy."""
    from coirl.sim.benchmark import benchmark

    spec = _spec(doc["plan"])
    rows = [n for n in spec.get("rows") or [] if per_seed_scenes(doc, n, world)]
    if not rows:
        return []
    benches = {n: benchmark(per_seed_scenes(doc, n, world)) for n in rows}
    tw = doc["plan"].get("test_world" if world == "dev" else "final_world") or {}
    sim = doc["plan"].get("sim") or {}
    n_scenes = sorted({c for b in benches.values() for c in b["scenes"]})
    head = ["row", "seeds", *(lab for _, lab in METRICS)]
    body = [[label(n), str(benches[n]["seeds"]), *(_ci(benches[n]["metrics"][k]) for k, _ in METRICS)] for n in rows]
    tax_head = ["row", *(lab for _, lab in TAXONOMY_LABELS), "no failure"]
    tax = [[label(n), *(f"{benches[n]['taxonomy']['share'][c] * 100:.0f} ({benches[n]['taxonomy']['first'][c] * 100:.0f})"
                        for c, _ in TAXONOMY_LABELS), f"{benches[n]['taxonomy']['first']['none'] * 100:.0f}"]
           for n in rows]
    title = "the development world" if world == "dev" else "the final world"
    return [f"## The ladder: closed loop on {title}", "", *([worlds_statement(doc), ""] if world == "dev" else []),
            f"`coirl sim` on scenes `{sim.get('scenes', 'val')}` of `{tw.get('dataroot')}` (the plan's preset with seed "
            f"{tw.get('seed')}; {', '.join(map(str, n_scenes))} scenes a seed), agents `{sim.get('agents', 'log')}`, "
            "the route-frame command. Each cell: the mean over seeds of the mean over scenes, and its 95 % two-level "
            "bootstrap interval over seeds and scenes (docs/closed_loop.md). Baseline rows are one deterministic run.", "",
            *table(head, body), "",
            "Failure taxonomy: the share of scenes (%) with each class, and in brackets the share whose first failure it "
            "is (docs/closed_loop.md, *Failure taxonomy*).", "", *table(tax_head, tax), ""]


def ladder_verdicts(doc: dict, ctx: dict) -> list[str]:
    """``## Where driving is lost``: the plan's comparisons with their tests, then one sentence each."""
    spec, alpha = _spec(doc["plan"]), ctx["alpha"]
    lines, said = [], []
    for c in spec.get("comparisons") or []:
        test = ctx["tests"].get(f"ladder|{c['label']}")
        if test is None:
            continue
        kind = "seeds (permutation)" if _is_trained(doc, c["a"]) and _is_trained(doc, c["b"]) else "scenes (paired sign flip)"
        lines.append([c["label"], f"{label(c['a'])} vs {label(c['b'])}", kind, *cells(test),
                      judge(test, alpha, ("lower", "higher"))])
        pa, pb = (statistics.mean(seed_means(per_seed_scenes(doc, n))) for n in (c["a"], c["b"]))
        said.append(f"- {c['label'][0].upper()}{c['label'][1:]}: {label(c['a'])} {pa:.3f} against {label(c['b'])} "
                    f"{pb:.3f} PDMS, a difference of {pa - pb:+.3f}; "
                    + (f"significant after the correction (Holm p = {test['holm']:.3f} < {alpha})." if test["holm"] < alpha
                       else f"not significant after the correction (Holm p = {test['holm']:.3f})."))
    if not lines:
        return []
    m = len(ctx["tests"])
    return ["## Where driving is lost", "",
            f"PDMS differences, `a - b`; tests corrected together with every other verdict of this document (Holm over {m}).",
            "", *table(["question", "a vs b", "over", *columns(m), "verdict"], lines), "", *said, "",
            *decomposition(doc), ""]


def decomposition(doc: dict) -> list[str]:
    """The plan's ``ladder.decomposition`` (``{ceiling, middle, floor}``: e.g. the tracked expert,
    privileged IL, camera IL): the floor's PDMS loss against the ceiling split at the middle row,
    ``ceiling - middle`` (what the middle row still loses with its perception) and ``middle - floor``."""
    spec = _spec(doc["plan"]).get("decomposition")
    if not spec:
        return []
    vals = {k: seed_means(per_seed_scenes(doc, spec[k])) for k in ("ceiling", "middle", "floor")}
    if not all(vals.values()):
        return []
    c, mid, f = (statistics.mean(vals[k]) for k in ("ceiling", "middle", "floor"))
    total = c - f
    if abs(total) < 1e-9:
        return [f"- {label(spec['floor'])} scores as {label(spec['ceiling'])} ({c:.3f}): no loss to split."]
    return [f"- Of the {total:.3f} PDMS {label(spec['floor'])} loses against {label(spec['ceiling'])} ({f:.3f} against "
            f"{c:.3f}), {c - mid:.3f} ({(c - mid) / total * 100:.0f} %) is still lost by {label(spec['middle'])} "
            f"({mid:.3f}), and {mid - f:+.3f} ({(mid - f) / total * 100:.0f} %) lies between {label(spec['middle'])} "
            f"and {label(spec['floor'])}."]


def _share_removed(doc: dict, variant: str, row: str) -> tuple[list[float], list[float]]:
    """Per seed: the variant's PDMS minus the row's, and that as a share of the row's gap to the tracked expert."""
    top = seed_means(per_seed_scenes(doc, CEILING))
    ceiling = statistics.mean(top) if top else None  # a partial document may not have the baselines yet
    base = {r["seed"]: statistics.mean(seed_means([r["sim"]["per_scene"]])) for r in runs_of(doc["results"], row)
            if r.get("sim")}
    gains, shares = [], []
    for d in _diag_runs(doc, variant):
        if d["seed"] in base:
            g = statistics.mean(seed_means([d["sim"]["per_scene"]])) - base[d["seed"]]
            gains.append(g)
            gap = None if ceiling is None else ceiling - base[d["seed"]]
            if gap is not None and abs(gap) > 1e-9:
                shares.append(g / gap)
    return gains, shares


def diagnostics_section(doc: dict, ctx: dict) -> list[str]:
    """``## Diagnostic runs``: each variant's PDMS, its gain over the row, the share of the row's
    PDMS loss it removes, and for start offsets the share of scenes where the planner steered back."""
    diag = _spec(doc["plan"]).get("diagnostics") or {}
    row = diag.get("row")
    lines = []
    for v in diag.get("variants") or []:
        runs = _diag_runs(doc, v["name"])
        if not runs:
            continue
        gains, shares = _share_removed(doc, v["name"], row)
        back = [m.get("steered_back") for d in runs for m in d["sim"]["per_scene"].values()]
        known = [b for b in back if b is not None]
        test = ctx["tests"].get(f"ladder|diagnostic|{v['name']}")
        lines.append([v["name"], f"`{' '.join(v.get('args') or [])}`", str(len(runs)),
                      agg(seed_means([d["sim"]["per_scene"] for d in runs])), agg(gains), agg(shares),
                      f"{np.mean(known) * 100:.0f} % of {len(known)}" if known else "-",
                      *(cells(test) if test else ["", "", ""])])
    if not lines:
        return []
    m = len(ctx["tests"])
    base = [r for r in runs_of(doc["results"], row) if r.get("sim")]
    return ["## Diagnostic runs", "",
            f"The checkpoints of `{row}` (PDMS {agg(seed_means([r['sim']['per_scene'] for r in base]))} over its "
            f"{len(base)} seeds; the variants drove seeds "
            f"{sorted({d['seed'] for d in doc.get('diagnostics') or [] if d.get('sim')})}) driven again with one sim option changed. *Share of the loss removed*: the gain over "
            f"the row's own seed as a share of that seed's gap to the tracked expert (mean ± std over seeds). "
            "*Steered back*: scenes whose route offset 3 s after an offset start is at most half the start's. Tests: "
            f"paired over scenes, corrected with the document's other verdicts (Holm over {m}).", "",
            *table(["variant", "sim options", "seeds", "PDMS", "gain", "share of the loss removed", "steered back",
                    *columns(m)], lines), ""]


def ladder_final_section(doc: dict, ctx: dict) -> list[str]:
    """``## The ladder: closed loop on the final world`` (after ``--final``; nothing before)."""
    return ladder_section(doc, ctx, "final") if doc.get("final") else []
