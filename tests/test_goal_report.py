"""The closed-loop goal of issue 31 and its account (coirl/experiments/goal_report.py) on
constructed results, every expected cell typed out."""

from __future__ import annotations

import pytest

from coirl.config import UserError
from coirl.experiments.report import render_markdown

SCENES = ("s1", "s2")


def _scenes(p: float, nc: float = 1.0) -> dict[str, dict]:
    return {sc: {"pdms": p, "nc": nc, "dac": 1.0, "ep": 0.5, "ttc": 1.0, "comfort": 1.0, "failures": [],
                 "first_failure": "none", "steered_back": None, "route_offsets_m": [0.0] * 4} for sc in SCENES}


def _run(name: str, seed: int, dev: float, final: float, l2: float, drift=None) -> dict:
    hist = [{"step": k, "reward_mean": 1.0 + k, "wm_chain_error_step1": v, "wm_chain_copy_error": 4.0,
             "wm_chain_gap_step2": 0.5 if name == "C" else 0.25} for k, v in enumerate(drift or [])]
    return {"name": name, "seed": seed, "steps": 300, "seconds": 1.0, "ckpt": f"{name}-{seed}.ckpt", "commit": "c1",
            "test": {"il": {"L2_avg": l2, "Col_avg": 2.0}, "rl": {"L2_avg": l2 + 1, "Col_avg": 3.0}},
            "sim": {"per_scene": _scenes(dev, nc=0.5 if name == "K" else 1.0)}, "final_sim": {"per_scene": _scenes(final)},
            "diagnostics": hist}


def _doc(final: bool = True) -> dict:
    results = []
    for s in range(5):
        results += [_run("C", s, 0.3, 0.5 + 0.01 * s, 1.0 + 0.01 * s, drift=[1.0, 1.0, 1.0, 2.0 + s]),
                    _run("C2", s, 0.3, 0.3 + 0.01 * s, 1.2 + 0.01 * s),
                    _run("K", s, 0.2, 0.2, 1.0, drift=[1.0, 1.0, 1.0, 1.0]),
                    _run("L", s, 0.1, 0.1 + 0.01 * s, 1.0 + 0.02 * s),
                    # C3 fails only the half gap; C4 only the test (above the target on average, seeds all over)
                    _run("C3", s, 0.3, 0.3 + 0.01 * s, 1.0 + 0.01 * s),
                    _run("C4", s, 0.3, (0.9, 0.05, 0.9, 0.05, 0.9)[s], 1.0 + 0.01 * s)]
    plan = {"dataroot": "d", "seeds": list(range(5)), "runs": [{"name": n} for n in ("C", "C2", "C3", "C4", "K", "L")],
            "test_world": {"dataroot": "dev", "seed": 101}, "final_world": {"dataroot": "fin", "seed": 202},
            "sim": {"baselines": ["expert_tracked"]}, "sections": ["ladder_goal", "ladder_account"],
            "ladder": {"goal": [{"label": "cameras", "candidate": "C", "law": "L"},
                                {"label": "weak", "candidate": "C2", "law": "L"},
                                {"label": "short", "candidate": "C3", "law": "L"},
                                {"label": "noisy", "candidate": "C4", "law": "L"}],
                       "controls": [{"row": "C", "control": "K"}]}}
    base = {"expert_tracked": {"per_scene": _scenes(0.8)}}
    doc = {"plan": plan, "plan_file": "p.yaml", "results": results, "test_world_baselines": base,
           "command": "coirl experiments", "date": "today", "seconds": 1.0, "machine": "m", "longtail": []}
    if final:
        doc.update(final_world_baselines=base, final={"dataroot": "fin", "seed": 202, "date": "later",
                                                      "existed_before": False})
    return doc


def test_goal_is_judged_on_the_final_world_with_its_three_criteria():
    md = render_markdown(_doc(), [])
    # C: 0.52 against LAW 0.12, target 0.12 + 0.68 / 2 = 0.46; separated seeds: p = 2/252, Holm over 4
    # (C, C2, C3 at 2/252 and C4's larger p: 4 x 2/252 = 0.032 for the three)
    assert ("| cameras | C | 0.520 | 0.120 | 0.800 | 0.460 | 59 % | higher by 0.400 | 0.008 | 0.032 | "
            "1.020 vs 1.040 (+0.032) | met |") in md
    assert ("| weak | C2 | 0.320 | 0.120 | 0.800 | 0.460 | 29 % | higher by 0.200 | 0.008 | 0.032 | "
            "1.220 vs 1.040 (+0.032) | not met |") in md
    assert ("| short | C3 | 0.320 | 0.120 | 0.800 | 0.460 | 29 % | higher by 0.200 | 0.008 | 0.032 | "
            "1.020 vs 1.040 (+0.032) | not met |") in md
    assert "- short: C3 scores 0.320 PDMS" in md and "not met: it closes 29 % of the gap, not half: 0.140 PDMS short" in md
    noisy = next(line for line in md.splitlines() if line.startswith("| noisy |"))
    assert "| C4 | 0.560 | 0.120 | 0.800 | 0.460 | 65 % | higher by 0.440 |" in noisy and noisy.endswith("| not met |")
    assert "- noisy: C4 scores 0.560 PDMS" in md and "the goal is not met: it does not beat L after the correction" in md
    assert "- cameras: C scores 0.520 PDMS on the final world against L's 0.120 and the ceiling's 0.800; the goal is met." in md
    assert ("the goal is not met: it closes 29 % of the gap, not half: 0.140 PDMS short of the target 0.460; its open-loop "
            "L2 exceeds L's by 0.180 m, more than the seed spread 0.032.") in md


def test_before_the_final_world_the_goal_is_not_judged():
    md = render_markdown(_doc(final=False), [])
    assert "Not judged: the final world `fin` has not been driven" in md and "| cameras |" not in md


def test_account_gives_the_rl_gradients_effect_and_the_drift_per_seed():
    md = render_markdown(_doc(), [])
    # C - K per seed: PDMS 0.1, NC 0.5, DAC 0, EP 0, TTC 0; IL L2 0.01 s (0.02 ± 0.016); reward equal
    assert ("| C | 0.100 ± 0.000 | 0.500 ± 0.000 | 0.000 ± 0.000 | 0.000 ± 0.000 | 0.000 ± 0.000 | 0.020 ± 0.016 | "
            "0.000 ± 0.000 | 0.020 ± 0.016 | 0.000 ± 0.000 | 0.000 ± 0.000 | n/a | n/a | n/a | n/a |") in md
    # the last quarter of [1, 1, 1, 2 + s]: 2 + s, mean 4 ± 1.6; K: 1; copy 4; gap 2: 0.5 (C: 0.5 / (2 + s), mean 0.145) and 0.25 (K)
    assert "| C | 4 ± 0 | 4 ± 1.6 | 0.5 ± 0 | n/a | n/a | 1 ± 0.4 | 0.145 ± 0.067 |" in md
    assert "| K | 4 ± 0 | 1 ± 0 | 0.25 ± 0 | n/a | n/a | 0.25 ± 0 | 0.25 ± 0 |" in md
    assert "| C2 |" not in md.split("## How far the world model drifts")[1]  # logged no drift


@pytest.mark.parametrize("bad, match", [
    ({"goal": [{"label": "x", "candidate": "Q", "law": "L"}]}, r"ladder.goal\[0\].candidate: 'Q' is not a run"),
    ({"goal": [{"candidate": "C", "law": "L"}]}, r"ladder.goal\[0\]: needs a label"),
    ({"goal": [{"label": "x", "candidate": "C", "law": "L", "actor": "rx"}]}, r"ladder.goal\[0\].actor"),
    ({"goal": [{"label": "x", "candidate": "C", "law": "L", "ceiling": "oracle"}]}, r"ladder.goal\[0\].ceiling"),
    ({"controls": [{"row": "C", "control": "Z"}]}, r"ladder.controls\[0\].control: 'Z' is not a run"),
])
def test_goal_and_control_fields_are_checked(bad, match):
    from coirl.experiments.goal_report import validate

    with pytest.raises(UserError, match=match):
        validate("p.yaml", {**_doc()["plan"], "ladder": bad})


def test_the_closed_loop_rl_plan_loads_and_every_reused_row_matches_the_ladder():
    """configs/experiments/closed_loop_rl.yaml: its reused rows are found in docs/ladder's results
    with this plan's spec (the runner would refuse otherwise), for every seed."""
    from coirl.experiments.plan import load_plan, run_spec
    from coirl.experiments.runner import reused
    from tests.conftest import REPO

    plan = load_plan(str(REPO / "configs/experiments/closed_loop_rl.yaml"))
    plan["reuse"] = [{**e, "from": str(REPO / e["from"])} for e in plan["reuse"]]
    got = {}
    for run in plan["runs"]:
        for seed in plan["seeds"]:
            r = reused(plan, run, seed, run_spec(plan, run, seed, ["--num_threads", "1"]))
            if r is not None:
                got.setdefault(run["name"], []).append(r["reused_from"]["name"])
    assert got == {"camera LAW": ["camera LAW"] * 5, "camera CoIRL-AD": ["camera CoIRL-AD"] * 5,
                   "camera combination": ["camera combination"] * 5,
                   "privileged LAW": ["privileged LAW ego status"] * 5}
    assert {g["label"] for g in plan["ladder"]["goal"]} == {"cameras", "privileged"}


def test_header_names_each_reused_row_and_the_worlds_statement_names_only_what_ran():
    from coirl.experiments.ladder_report import worlds_statement

    doc = _doc()
    for r in doc["results"]:
        if r["name"] == "L":
            r["reused_from"] = {"from": "docs/ladder", "name": "LAW", "commit": "c0"}
            r["commit"] = "c0" if r["seed"] < 3 else "c9"
    md = render_markdown(doc, [])
    assert ("- L: reused from `docs/ladder` (its row `LAW`, trained with commit c0, c9): not trained again by this plan.\n\n"
            in md) and md.count("reused from") == 1
    assert "gave every figure of the ladder and its verdicts;" in worlds_statement(doc)
    doc["diagnostics"] = [{"row": "C"}]
    assert "gave every figure of the ladder, its verdicts and the diagnostics;" in worlds_statement(doc)
    assert "on later, after all 30 runs had finished; it was generated by that call." in worlds_statement(doc)
    doc["final"]["plan_rows"] = ["C", "C2", "C3", "C4", "K", "L"]  # the plan's rows when --final drove it
    assert worlds_statement(doc).endswith("after all 30 runs had finished; it was generated by that call.")
    doc["final"]["plan_rows"] = ["C", "K", "L", "C4"]  # C2 and C3 added to the plan after the final world
    assert worlds_statement(doc).endswith(
        "after all 20 runs the plan then held had finished; it was generated by that call. The 10 runs of the rows "
        "added to the plan since (C2, C3) were trained after it and are not driven on it.")


def test_a_candidate_significantly_below_law_is_said_to_be_so():
    """A candidate below LAW on every seed (0.05 against 0.10-0.14): the permutation p is 2/252, so it
    is significant after Holm over the one goal, and the sentence says it scores below, not only that
    it does not beat LAW."""
    doc = _doc()
    doc["results"] = [r for r in doc["results"] if r["name"] == "L"] + [
        _run("W", s, 0.05, 0.05, 1.0 + 0.01 * s) for s in range(5)]
    doc["plan"] = {**doc["plan"], "runs": [{"name": "L"}, {"name": "W"}],
                   "ladder": {"goal": [{"label": "worse", "candidate": "W", "law": "L"}]}, "sections": ["ladder_goal"]}
    md = render_markdown(doc, [])
    assert "| worse | W | 0.050 | 0.120 | 0.800 | 0.460 | -10 % | lower by 0.070 | 0.008 | 0.008 |" in md
    assert ("the goal is not met: it closes -10 % of the gap, not half: 0.410 PDMS short of the target 0.460; it scores "
            "significantly below L after the correction (Holm p = 0.008, difference -0.070).") in md
