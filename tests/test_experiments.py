"""The experiment runner and its report (coirl.experiments): the runner on a 2-config, 1-seed,
few-step plan with a second world; the report's cells and verdicts against numbers typed out
here; the statistics against values enumerated by hand."""

from __future__ import annotations

import json

import pytest
import yaml

from tests.conftest import REPO, TINY_YAML


@pytest.fixture(scope="module")
def second_world(tmp_path_factory):
    """A second tiny world: the tiny world's recipe with synthesis seed 1 (other scenes)."""
    from coirl.datamodules import NuScenesDataModule
    from coirl.datamodules.synth import synthesize

    root = tmp_path_factory.mktemp("second_world") / "world"
    synthesize(root, preset="demo", seed=1, scenes=8, keyframes=10, image_size=(64, 36), workers=2, val_fraction=0.5)
    NuScenesDataModule(dataroot=str(root), image_size=(64, 36)).prepare_data()
    return root


def test_runner_writes_json_markdown_plots(tiny_world, second_world, tmp_path):
    from coirl.experiments import render, run_plan

    plan = {
        "dataroot": str(tiny_world), "preset": "demo", "seeds": [0],
        "test_world": {"dataroot": str(second_world), "seed": 1, "split": "val"}, "sim": {"scenes": "scene-0005"},
        "common": [TINY_YAML],
        "runs": [
            {"name": "LAW", "config": str(REPO / "configs/law.yaml")},
            {"name": "CoIRL-AD", "config": str(REPO / "configs/ablations/no_competition.yaml"),
             "args": ["--competition.mode", "exchange", "--competition.every_n_steps", "1",
                      "--competition.min_gap", "-1.0", "--competition.max_gap", "1.0e9"]},
        ],
        "longtail": {"baseline": "LAW", "model": "CoIRL-AD"},
        "sections": ["verdicts", "choices", "goal", "open_loop_test_world", "closed_loop_test_world", "claims",
                     "ablations", "notes", "planners", "convergence", "competition", "baselines", "longtail",
                     "training", "plots"],
        "goal": {"baseline": "LAW", "rows": ["CoIRL-AD"],
                 "criteria": [{"label": "Col avg", "value": "test_world.il.Col_avg", "want": "lower"},
                              {"label": "PDMS", "value": "sim.pdms", "want": "higher"}]},
        "choices": [{"chose": "the budget", "from": "an earlier plan", "read": ["validation"]}],
        "claims": [{"claim": "CoIRL-AD beats LAW in-city", "model": "CoIRL-AD", "baseline": "LAW"}],
        "ablations": [{"question": "the RL side", "full": "CoIRL-AD", "ablated": "LAW"}],
        "baselines": {"LAW": ["CoIRL-AD"]},
        "notes": "tiny test plan",
    }
    plan_file = tmp_path / "plan.yaml"
    plan_file.write_text(yaml.safe_dump(plan))
    extra = ["--trainer.fast_dev_run", "0", "--trainer.max_steps", "3", "--trainer.limit_val_batches", "1",
             "--trainer.val_check_interval", "1", "--trainer.limit_test_batches", "3", "--model.log_figures", "false"]
    doc = run_plan(str(plan_file), str(tmp_path / "out"), extra)
    out = tmp_path / "out"
    saved = json.loads((out / "results.json").read_text())
    assert [r["name"] for r in saved["results"]] == ["LAW", "CoIRL-AD"]
    law, coirl = saved["results"]
    assert set(law["test"]) == {"il", "const_vel", "mean_cmd"} and set(coirl["test"]) >= {"il", "rl"}
    assert law["steps"] == coirl["steps"] == 3
    assert [s for s, _ in law["val_curve"]["il"]] == [1, 2, 3] and set(coirl["val_curve"]) == {"il", "rl"}
    assert law["commit"] and saved["machine"] and saved["commit"]
    assert all(0 <= coirl["test"]["il"][k] < 100 for k in ("L2_avg", "Col_avg"))
    assert coirl["competition"]["history"] and coirl["diagnostics"]
    assert len(saved["longtail"]) == 4  # 2 models x {l2, collision}
    # each run tested open loop and driven closed loop on the test world; the baselines driven once
    for r in (law, coirl):
        assert set(r["test_world"]) >= {"il", "const_vel"} and r["test_world"]["il"]["count"] > 0
        assert r["sim"]["scenes"] == 1 and 0.0 <= r["sim"]["pdms"] <= 1.0
    # another world: constant velocity (no training involved) scores otherwise on its validation split
    assert law["test_world"]["const_vel"]["L2_avg"] != law["test"]["const_vel"]["L2_avg"]
    assert set(saved["test_world_baselines"]) == {"cv", "expert"}
    assert saved["test_world_baselines"]["expert"]["nc"] == 1.0
    md = (out / "results.md").read_text()
    assert "| CoIRL-AD: RL actor |" in md and "| LAW: IL actor |" in md and "## Long-tail subsets" in md
    assert "coirl experiments" in md and "tiny test plan" in md
    assert "None of the plan's 1 recorded choices read the test world." in md
    assert (out / "competition_wins.png").stat().st_size > 1000
    assert (out / "val_l2.png").stat().st_size > 1000
    assert_markdown_matches_json(md, saved)
    assert doc["results"][1]["test"] == coirl["test"]
    (out / "results.md").unlink()  # re-rendering from results.json reproduces the document
    render(str(out))
    assert (out / "results.md").read_text() == md


def _row(lines: list[str], label: str, section: str) -> list[str]:
    start = next(i for i, ln in enumerate(lines) if ln.startswith(section))
    hits = [ln for ln in lines[start:] if ln.startswith(f"| {label} |")]
    assert hits, f"no row {label!r} under {section!r}"
    return [c.strip() for c in hits[0].strip("|").split("|")]


def assert_markdown_matches_json(md: str, doc: dict) -> None:
    """The document's cells are the JSON's numbers, worked out here: one seed a row, so a cell is
    the value itself to 3 decimals, and a verdict of one value against one has p = 1 (both splits
    of two values differ by as much)."""
    lines = md.splitlines()
    law, coirl = doc["results"]
    columns = ["L2_1s", "L2_2s", "L2_3s", "L2_avg", "Col_1s", "Col_2s", "Col_3s", "Col_avg", "L2xCol"]
    for r in (law, coirl):
        for actor, label in (("il", "IL actor"), ("rl", "RL actor"), ("const_vel", "baseline const_vel")):
            if actor in r["test"]:
                cells = _row(lines, f"{r['name']}: {label}", "## Planners")
                assert cells[1:10] == [f"{r['test'][actor][c]:.3f}" for c in columns] and cells[10] == "1"
        curve = r["val_curve"]["il"]  # validations after 1, 2, 3 of 3 steps: the one at or before 80 % is step 2
        a, b = curve[1][1], curve[2][1]
        cells = _row(lines, f"{r['name']} | IL actor", "## Budget: convergence")
        assert cells[2:5] == [f"{a:.3f}", f"{b:.3f}", f"{100 * (b - a) / a:.3f}"]
    hist = coirl["competition"]["history"]
    cells = _row(lines, "CoIRL-AD | 0", "## Competition")
    assert cells[2] == str(len(hist)) == "3"  # a comparison every step
    assert cells[3:6] == [str(sum(h["action"] == k for h in hist)) for k in ("keep", "merge", "replace")]
    # every comparison of the document, counted here: goal 2, claims 2 + 2 per long-tail subset with
    # both rows tested, ablations 2 (LAW has no RL actor), baselines 4
    subsets = sum(all(r["test"] for r in doc["longtail"] if r["name"].endswith(f"(long-tail {k})"))
                  for k in ("l2", "collision"))
    m = 2 + 2 + 2 * subsets + 2 + 4
    assert f"Holm's method over all {m} comparisons" in md
    x, y = coirl["test"]["il"]["L2_avg"], law["test"]["il"]["L2_avg"]
    way = "lower" if x < y else "higher"
    claim = [ln for ln in lines if ln.startswith("- CoIRL-AD beats LAW in-city")]
    assert claim and (f"L2 avg {x:.3f} vs {y:.3f} m: {way} by {abs(x - y):.3f} (p = 1.000; Holm over {m}: 1.000): "
                      "**no significant difference**") in claim[0]
    assert any(ln.startswith("- the RL side (IL actors, CoIRL-AD vs LAW)") for ln in lines)
    x, y = coirl["test_world"]["il"]["Col_avg"], law["test_world"]["il"]["Col_avg"]
    cells = _row(lines, "CoIRL-AD | Col avg", "## The goal")
    assert cells[3:9] == [f"{x:.3f}", f"{y:.3f}", "equal" if x == y else f"{'lower' if x < y else 'higher'} by {abs(x - y):.3f}",
                          "1.000", "1.000", "not met"]
    cells = _row(lines, "CoIRL-AD | IL actor | LAW | L2 avg", "## Each row against its baseline")
    assert cells[4:6] == [f"{coirl['test']['il']['L2_avg']:.3f}", f"{law['test']['il']['L2_avg']:.3f}"]
    for r in doc["longtail"]:
        if r["test"]:
            cells = _row(lines, f"{r['name']}: IL actor", "## Long-tail subsets")
            assert cells[4] == f"{r['test']['il']['L2_avg']:.3f}"
        else:  # an empty subset (no collision at 3 s of either model, say): no row
            assert r["n_tokens"] == 0


# ------------------------------------------------------------------ the statistics, by hand
def test_permutation_p_is_exact_and_two_sided():
    from coirl.experiments.stats import permutation_p

    # 20 splits of 6 values; only {1,2,3} | {4,5,6} and its mirror differ by 3: 2 / 20
    assert permutation_p([1, 2, 3], [4, 5, 6]) == pytest.approx(0.1)
    assert permutation_p([4, 5, 6], [1, 2, 3]) == pytest.approx(0.1)
    # 10 splits of 1..5 into 2 + 3: difference (5 s - 30) / 6 for the pair's sum s; |.| >= 2.5 for s = 3 and s = 9
    assert permutation_p([1, 2], [3, 4, 5]) == pytest.approx(0.2)
    assert permutation_p([1, 3], [2, 4, 5]) == pytest.approx(0.4)  # s = 4: also s <= 4 (2) or s >= 8 (2)
    assert permutation_p([1.0, 1.0], [1.0, 1.0]) == 1.0  # ties: every split as far as the observed one
    with pytest.raises(ValueError, match="no values"):
        permutation_p([], [1.0])


def test_sign_flip_p_against_a_constant():
    from coirl.experiments.stats import sign_flip_p

    # d = 1, 2, 3: of the 8 sign patterns only +++ and --- reach |sum| 6
    assert sign_flip_p([1, 2, 3], 0.0) == pytest.approx(0.25)
    # d = 1, -1, 2 (sum 2): sums +-4, +-2 (twice each sign) reach 2, the two 0s do not: 6 / 8
    assert sign_flip_p([1.5, -0.5, 2.5], 0.5) == pytest.approx(0.75)


def test_holm_adjusts_step_down_and_keeps_the_order():
    from coirl.experiments.stats import holm

    # sorted 0.01, 0.03, 0.04 -> 3 x 0.01, 2 x 0.03, max(1 x 0.04, 0.06)
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.01]) == pytest.approx([0.5, 0.02])
    assert holm([0.6, 0.6]) == pytest.approx([1.0, 1.0])  # capped at 1
    assert holm([]) == []


def test_smallest_p_and_seeds_needed():
    from coirl.experiments.stats import seeds_needed, smallest_p

    assert smallest_p(3, 3) == pytest.approx(2 / 20) and smallest_p(5, 3) == pytest.approx(1 / 56)
    assert smallest_p(3) == pytest.approx(2 / 8)
    assert seeds_needed(0.05, 1) == 4  # 2 / 70 < 0.05 <= 2 / 20
    assert seeds_needed(0.05, 148) == 8  # 148 x 2 / 3432 >= 0.05 > 148 x 2 / 12870


# ------------------------------------------------------------------ the report on made-up results
def _cell(l2: float, col: float) -> dict:
    return {"L2_avg": l2, "Col_avg": col}


def _doc(plan: dict, results: list[dict], **extra) -> dict:
    base = {"dataroot": "d", "seeds": sorted({r["seed"] for r in results}), "runs": []}
    return {"plan": {**base, **plan}, "plan_file": "plan.yaml", "command": "coirl experiments --plan plan.yaml",
            "date": "today", "seconds": 60.0, "results": results, **extra}


def _result(name: str, seed: int, **test) -> dict:
    return {"name": name, "seed": seed, "steps": 10, "seconds": 60.0, "test": test}


def test_report_cells_and_verdicts_are_the_numbers():
    """Cells are mean ± sample std over seeds; a claim prints the measured direction, the exact p
    and the Holm-adjusted p over every comparison of the document (typed out here)."""
    from coirl.experiments.report import render_markdown

    a_l2, b_l2, col = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [0.2, 0.4, 0.9]
    results = [_result("A", s, il=_cell(a_l2[s], col[s])) for s in range(3)]
    results += [_result("B", s, il=_cell(b_l2[s], col[s])) for s in range(3)]
    plan = {"sections": ["verdicts", "claims", "planners", "baselines"],
            "claims": [{"claim": "A beats B", "model": "A", "baseline": "B"}], "baselines": {"B": ["A"]},
            "notes": "not a declared section"}
    md = render_markdown(_doc(plan, results), [])
    # Col: mean 0.5, std sqrt((0.09 + 0.01 + 0.16) / 2) = 0.3606
    assert "| A: IL actor | n/a | n/a | n/a | 2.000 ± 1.000 | n/a | n/a | n/a | 0.500 ± 0.361 | n/a | 3 |" in md
    # 4 comparisons: L2 twice at p = 0.1, Col twice equal at p = 1; Holm: 4 x 0.1, then 1
    assert "over all 4 comparisons of this document (claims 2, baselines 2)" in md and "0 of 4 are" in md
    assert ("- A beats B (deployed IL actors, A vs B): L2 avg 2.000 ± 1.000 vs 5.000 ± 1.000 m: lower by 3.000 "
            "(p = 0.100; Holm over 4: 0.400): **no significant difference**; Col avg 0.500 ± 0.361 vs 0.500 ± 0.361 %: "
            "equal (p = 1.000; Holm over 4: 1.000): **no significant difference**") in md
    assert "| A | IL actor | B | L2 avg | 2.000 ± 1.000 | 5.000 ± 1.000 | lower by 3.000 | 0.100 | 0.400 | no significant difference |" in md
    assert "the smallest p the test can give is 0.100" in md and "at least 5 seeds a row" in md
    assert "## Planners" in md and "## Notes" not in md and "## Training" not in md  # only the declared sections


def test_a_significant_claim_says_which_way():
    """Four seeds apart (p = 2 / 70, one comparison): reproduced when the model is lower,
    contradicted when it is higher."""
    from coirl.experiments.report import render_markdown

    low, high = [1.0, 1.1, 1.2, 1.3], [2.0, 2.1, 2.2, 2.3]
    for model, word, way in ((low, "reproduced", "lower"), (high, "contradicted", "higher")):
        other = high if model is low else low
        results = [_result("M", s, il={"L2_avg": model[s]}) for s in range(4)]
        results += [_result("L", s, il={"L2_avg": other[s]}) for s in range(4)]
        md = render_markdown(_doc({"sections": ["claims"], "claims": [{"claim": "M beats L", "model": "M", "baseline": "L"}]},
                                  results), [])
        assert f"{way} by 1.000 (p = 0.029; Holm over 1: 0.029): **{word}**" in md


# ------------------------------------------------------------------ the RL sections
def _fake_run(name: str, seed: int, col: float, l2: float, pdms: float, at_fault: int) -> dict:
    tw = {"il": {"Col_avg": col, "L2_avg": l2, **{f"Col_steps{p}": col for p in ("12", "34", "56")},
                 **{f"L2_steps{p}": l2 for p in ("12", "34", "56")}}}
    hist = [{"step": s, "sigma_floor_share": 0.5, "vref_std_step1": 0.1, "return_std_step1": 0.4,
             "collision_signal_step1": 0.2, "adv_corr_pggs": 0.9, "sigma_step1": 0.3, "wm_error_il": 0.01,
             "wm_error_rl": 0.02} for s in (100, 500, 600)]
    comp = {"history": [{"step": 100, "score_il": -1.0, "score_rl": -0.5, "winner": "rl", "action": "replace",
                         "exchanged": True, "score_il_after": -0.5, "score_rl_after": -0.5}]}
    return {"name": name, "seed": seed, "steps": 600, "seconds": 60.0, "test_world": tw, "diagnostics": hist, "competition": comp,
            "sim": {"pdms": pdms, "nc": 1.0, "dac": 1.0, "ep": 0.9, "collisions": at_fault, "at_fault_collisions": at_fault}}


GOAL = {"baseline": "LAW", "rows": ["good", "worse"],
        "criteria": [{"label": "Col avg", "value": "test_world.il.Col_avg", "want": "lower"},
                     {"label": "L2 avg", "value": "test_world.il.L2_avg", "want": "not higher"}]}
CV = {"cv": {"pdms": 0.4, "nc": 0.5, "dac": 0.5, "ep": 0.9, "collisions": 9, "at_fault_collisions": 8}}


def _rl_doc(plan: dict, results: list[dict]) -> dict:
    return {"plan": {"test_world": {"dataroot": "t"}, "runs": [], **plan}, "results": results, "test_world_baselines": CV}


def _section(doc: dict, name: str) -> str:
    from coirl.experiments.report import render_markdown

    return render_markdown({**_doc({}, []), **doc, "plan": {"dataroot": "d", "seeds": [0], **doc["plan"], "sections": [name]}}, [])


def test_goal_verdicts_follow_the_numbers():
    """Five seeds a row, four comparisons: completely separated rows give p = 2 / 252 = 0.008 and
    a Holm-adjusted 4 x 0.008 = 0.032; equal rows p = 1. Typed out here."""
    results = [_fake_run("LAW", s, col=5.0 + 0.1 * s, l2=2.0, pdms=0.30, at_fault=5) for s in range(5)]
    results += [_fake_run("good", s, col=3.0 + 0.1 * s, l2=2.0, pdms=0.50, at_fault=2) for s in range(5)]
    results += [_fake_run("worse", s, col=5.0 + 0.1 * s, l2=2.5, pdms=0.31, at_fault=5) for s in range(5)]
    md = _section(_rl_doc({"goal": GOAL}, results), "goal")
    # std of 3.0 .. 3.4: sqrt(0.1 / 4) = 0.158
    assert "| good | Col avg | lower | 3.200 ± 0.158 | 5.200 ± 0.158 | lower by 2.000 | 0.008 | 0.032 | met |" in md
    assert "| good | L2 avg | not higher | 2.000 ± 0.000 | 2.000 ± 0.000 | equal | 1.000 | 1.000 | met |" in md
    assert "| worse | Col avg | lower | 5.200 ± 0.158 | 5.200 ± 0.158 | equal | 1.000 | 1.000 | not met |" in md
    assert "| worse | L2 avg | not higher | 2.500 ± 0.000 | 2.000 ± 0.000 | higher by 0.500 | 0.008 | 0.032 | not met |" in md
    assert "Holm p (over 4)" in md
    assert "- good: goal **met** (2 of 2 criteria met)." in md and "- worse: goal **not met** (0 of 2 criteria met)." in md
    assert "- Rows that meet the goal: good." in md
    # against a constant: five seeds all 0.1 above constant velocity's 0.4, sign flips: 2 / 32
    spec = {**GOAL, "rows": ["good"], "criteria": [{"label": "PDMS against constant velocity", "value": "sim.pdms",
                                                   "against": "test_world_baselines.cv.pdms", "want": "higher"}]}
    md = _section(_rl_doc({"goal": spec}, results), "goal")
    assert "| good | PDMS against constant velocity | higher | 0.500 ± 0.000 | 0.400 | higher by 0.100 | 0.062 | 0.062 | not met |" in md


def test_the_test_world_statement_comes_from_the_plans_choices():
    results = [_fake_run(n, s, col=4.0, l2=2.0, pdms=0.3, at_fault=3) for n in ("LAW", "good", "worse") for s in range(3)]
    chose = [{"chose": "the row good", "rows": ["good"], "from": "seeds 0-1", "read": ["validation", "test_world"]}]
    md = _section(_rl_doc({"goal": GOAL, "choices": chose}, results), "goal")
    assert "The test world was read for 1 of the plan's 1 recorded choices (Choices): the row good (rows: good)." in md
    assert "- good: goal **not met** (1 of 2 criteria met; made by a choice that read the test world)." in md
    assert "- worse: goal **not met** (1 of 2 criteria met)." in md
    chose[0]["read"] = ["validation"]
    md = _section(_rl_doc({"goal": GOAL, "choices": chose}, results), "open_loop_test_world")
    assert "None of the plan's 1 recorded choices read the test world." in md
    md = _section(_rl_doc({"goal": GOAL}, results), "goal")
    assert "The plan records no choices (no `choices:`)" in md
    assert "never used" not in md
    from coirl.experiments.choices import section

    lines = section({"plan": {"choices": chose}}, {})
    assert lines[4] == "- the row good (rows: good). From: seeds 0-1. Read: the training world's validation split."


def test_rl_tables_follow_the_numbers():
    results = [_fake_run("LAW", s, col=5.0 + 0.1 * s, l2=2.0, pdms=0.30 + 0.01 * s, at_fault=5) for s in range(3)]
    results += [_fake_run("good", s, col=3.0 + 0.1 * s, l2=2.0 + 0.01 * s, pdms=0.50, at_fault=2) for s in range(3)]
    doc = _rl_doc({}, results)
    text = "\n".join(_section(doc, s) for s in ("open_loop_test_world", "closed_loop_test_world", "instruments", "exchanges"))
    assert "| good | IL actor | 2.010 ± 0.010 | 3.100 ± 0.100 |" in text
    assert "| LAW | 0.310 ± 0.010 | 1.000 ± 0.000 |" in text and "| constant velocity | 0.400 | 0.500 |" in text
    inst = [ln for ln in text.splitlines() if ln.startswith("| good | 0.250 ± 0.000 | 0.200 ± 0.000 | n/a | 0.900")]
    assert inst  # V_ref / R std = 0.1 / 0.4 over the last 20 %; no step 5-6 signal recorded
    assert "| good | 0 | 1 | 1 | 0 | +0.50 |" in text  # one exchange into the IL actor, its score +0.5


def _plan_with(tmp_path, **fields):
    plan = {"dataroot": "d", "seeds": [0], "test_world": {"dataroot": "t"},
            "runs": [{"name": "rl", "config": "c.yaml", "args": ["--competition.exchange", "decision_path"]},
                     {"name": "imitator", "config": "c.yaml",
                      "args": ["--competition.exchange", "decision_path", "--model.pg_estimator", "release",
                               "--model.beta", "1.0"]},
                     {"name": "one change", "config": "c.yaml",
                      "args": ["--competition.exchange", "decision_path", "--model.pg_estimator", "release"]}], **fields}
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan))
    return str(path)


CONTROL_VALUES = [{"label": "Col avg (IL)", "value": "test_world.il.Col_avg"}]


def test_a_control_that_changes_two_things_is_declared_confounded(tmp_path):
    """The plan must say why a control that changes two things is one (``confounded``), the
    report prints what it changes (from the plan's runs) and that text."""
    from coirl.config import UserError
    from coirl.experiments.plan import load_plan

    pairs = [{"row": "rl", "control": "imitator"}]
    with pytest.raises(UserError, match=r"controls.pairs\[0\]: 'imitator' changes 2 things against 'rl' "
                                        r"\(--model.pg_estimator release; --model.beta 1.0\)"):
        load_plan(_plan_with(tmp_path, controls={"values": CONTROL_VALUES, "pairs": pairs}))
    load_plan(_plan_with(tmp_path, controls={"values": CONTROL_VALUES, "pairs": [{"row": "rl", "control": "one change"}]}))
    pairs[0]["confounded"] = "beta moves too,\n  so the gain cannot be attributed"
    plan = load_plan(_plan_with(tmp_path, controls={"values": CONTROL_VALUES, "pairs": pairs}))
    results = [_fake_run("rl", s, col=3.0 + 0.1 * s, l2=2.0, pdms=0.3, at_fault=3) for s in range(3)]
    results += [_fake_run("imitator", s, col=4.0 + 0.1 * s, l2=2.0, pdms=0.3, at_fault=3) for s in range(3)]
    md = _section({"plan": plan, "results": results}, "controls")
    assert ("- **imitator** is the control of **rl**; it changes 2 things: `--model.pg_estimator release`, "
            "`--model.beta 1.0`. **Confounded** (the plan says): beta moves too, so the gain cannot be attributed") in md
    assert "| rl | imitator | Col avg (IL) | 3.100 ± 0.100 | 4.100 ± 0.100 | lower by 1.000 | 0.100 | 0.100 | no significant difference |" in md


def test_mechanisms_compare_each_row_with_the_one_it_changes():
    """Each mechanism row: its options beyond the observer's (from the plan's runs), then every value
    and instrument against the observer's, all in one family (here 1 value + 7 instruments)."""
    def run(name, seed, rl_col, floor):
        r = _fake_run(name, seed, col=4.0, l2=2.0, pdms=0.3, at_fault=3)
        r["test_world"]["rl"] = {"Col_avg": rl_col + 0.1 * seed}
        for h in r["diagnostics"]:
            h["sigma_floor_share"] = floor + 0.01 * seed
        return r

    runs = [{"name": "observer", "config": "c.yaml", "args": ["--competition.mode", "observe"]},
            {"name": "sigma", "config": "c.yaml", "args": ["--competition.mode", "observe", "--model.sigma_bound", "offset"]},
            {"name": "missing", "config": "c.yaml"}]
    results = [run("observer", s, 4.0, 0.5) for s in range(3)] + [run("sigma", s, 3.0, 0.0) for s in range(3)]
    spec = {"against": "observer", "rows": ["sigma", "missing"],
            "values": [{"label": "RL actor Col avg", "value": "test_world.rl.Col_avg"}]}
    md = _section({"plan": {"runs": runs, "mechanisms": spec}, "results": results}, "mechanisms")
    assert "- **sigma**: `--model.sigma_bound offset`" in md and "**missing**" not in md
    # p = 0.1 twice, 1 six times: Holm 8 x 0.1 = 0.8
    assert "| sigma | RL actor Col avg | 4.100 ± 0.100 | 3.100 ± 0.100 | lower by 1.000 | 0.100 | 0.800 | no significant difference |" in md
    assert "| sigma | sigma at floor (share) | 0.510 ± 0.010 | 0.010 ± 0.010 | lower by 0.500 | 0.100 | 0.800 |" in md
    assert "| sigma | WM error, IL tokens | 0.010 ± 0.000 | 0.010 ± 0.000 | equal | 1.000 | 1.000 |" in md
    assert "Holm p (over 8)" in md


def test_plan_fields_are_checked(tmp_path):
    from coirl.config import UserError
    from coirl.experiments.plan import load_plan

    with pytest.raises(UserError, match=r"sections: unknown \['goals'\]"):
        load_plan(_plan_with(tmp_path, sections=["goals"]))
    with pytest.raises(UserError, match="rl_report: replaced by"):
        load_plan(_plan_with(tmp_path, rl_report={"baseline": "rl"}))
    with pytest.raises(UserError, match=r"choices\[0\]: read \['the test world'\]"):
        load_plan(_plan_with(tmp_path, choices=[{"chose": "x", "from": "y", "read": ["the test world"]}]))
    with pytest.raises(UserError, match=r"goal: \['LAW'\] are not runs"):
        load_plan(_plan_with(tmp_path, goal={**GOAL, "rows": []}))
    with pytest.raises(UserError, match=r"claims\[0\]: \['B'\] are not runs"):
        load_plan(_plan_with(tmp_path, claims=[{"claim": "c", "model": "rl", "baseline": "B"}]))


def test_the_stored_plans_load_and_declare_their_reports():
    """The repository's plans pass the checks; the RL plan's controls are declared confounded and its
    stage-2 choice records that it read the test world."""
    from coirl.experiments.plan import load_plan

    for name in ("paper", "demo_check", "rl"):
        plan = load_plan(str(REPO / "configs/experiments" / f"{name}.yaml"))
        assert any("issue 29" in c for c in plan["caveats"])
    assert all(p.get("confounded") for p in plan["controls"]["pairs"])
    assert [c["read"] for c in plan["choices"]] == [["validation", "test_world"]]


# ------------------------------------------------------------------ the runner's bookkeeping
def test_runner_resumes_keeping_finished_runs(tmp_path, monkeypatch):
    """An interrupted plan continues where it stopped: results.json holds every finished (run,
    seed) as soon as it ends, a rerun keeps those whose settings match and runs the rest."""
    import coirl.experiments.runner as ex

    calls: list[tuple[str, int]] = []
    crash = [True]

    def fake_fit(plan, run, seed, out, extra):
        if (run["name"], seed) == ("B", 1) and crash:
            crash.clear()
            raise RuntimeError("the machine went away mid-plan")
        calls.append((run["name"], seed))
        cell = {"L2_avg": 1.0 + seed, "Col_avg": 0.5}
        return {"name": run["name"], "seed": seed, "seconds": 10.0, "config": run["config"], "steps": 5,
                "test": {"il": cell, "const_vel": cell, "mean_cmd": cell}, "test_json": "", "ckpt": "",
                "diagnostics": [], "competition": None}

    monkeypatch.setattr(ex, "_fit_and_test", fake_fit)
    plan = {"dataroot": "d", "seeds": [0, 1], "runs": [{"name": "A", "config": "a.yaml"},
                                                       {"name": "B", "config": "b.yaml"}]}
    plan_file = tmp_path / "plan.yaml"
    plan_file.write_text(yaml.safe_dump(plan))
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="went away"):
        ex.run_plan(str(plan_file), str(out))
    partial = json.loads((out / "results.json").read_text())
    assert partial["complete"] is False
    assert [(r["name"], r["seed"]) for r in partial["results"]] == [("A", 0), ("B", 0), ("A", 1)]
    ex.render(str(out))  # an interrupted plan's document: what has finished, said to be partial
    md = (out / "results.md").read_text()
    assert "partial: 3 of 4 runs finished" in md
    assert "| A: IL actor | n/a | n/a | n/a | 1.500 ± 0.707 |" in md
    calls.clear()
    doc = ex.run_plan(str(plan_file), str(out))
    assert calls == [("B", 1)]  # only the unfinished one ran
    assert doc["complete"] is True and [(r["name"], r["seed"]) for r in doc["results"]] == [
        ("A", 0), ("B", 0), ("A", 1), ("B", 1)]
    assert doc["run_seconds"] == 40.0
    calls.clear()
    plan["runs"][0]["args"] = ["--model.lr", "0.01"]  # a changed run is not the finished one
    plan_file.write_text(yaml.safe_dump(plan))
    ex.run_plan(str(plan_file), str(out))
    assert calls == [("A", 0), ("A", 1)]
    # a final world driven since (--final) stays on record when a row is added and the plan rerun
    driven = json.loads((out / "results.json").read_text())
    driven["final"] = {"date": "2026-12-21 23:00 UTC", "seed": 202, "rows": ["A"]}
    driven["final_world_baselines"] = {"expert": {"pdms": 0.8}}
    for r in driven["results"]:
        r["final_sim"] = {"pdms": 0.1 + r["seed"]} if r["name"] == "A" else None
    (out / "results.json").write_text(json.dumps(driven))
    plan["runs"].append({"name": "C", "config": "c.yaml"})
    plan_file.write_text(yaml.safe_dump(plan))
    calls.clear()
    doc = ex.run_plan(str(plan_file), str(out))
    assert calls == [("C", 0), ("C", 1)]
    assert doc["final"] == driven["final"] and doc["final_world_baselines"] == {"expert": {"pdms": 0.8}}
    assert {(r["name"], r["seed"]): r.get("final_sim") for r in doc["results"]} == {
        ("A", 0): {"pdms": 0.1}, ("A", 1): {"pdms": 1.1}, ("B", 0): None, ("B", 1): None, ("C", 0): None, ("C", 1): None}
    calls.clear()
    doc = ex.run_plan(str(plan_file), str(out), fresh=True)
    assert len(calls) == 6 and "final" not in doc  # a fresh plan has driven no final world yet


def test_order_rows_runs_every_seed_of_a_row_before_the_next(tmp_path):
    """``order: rows`` lists the jobs row by row in the plan's order (seeds in order within a row,
    a run's own ``seeds`` kept), so a shard that stops early leaves whole rows; any other order is
    an error naming the field."""
    from coirl.config import UserError
    from coirl.experiments.plan import load_plan, plan_jobs

    plan = {"dataroot": "d", "seeds": [0, 1, 2], "order": "rows",
            "runs": [{"name": "B", "config": "b.yaml"}, {"name": "A", "config": "a.yaml", "seeds": [0, 2]},
                     {"name": "C", "config": "c.yaml"}]}
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan))
    jobs = plan_jobs(load_plan(str(path)))
    assert [(s, r["name"]) for s, r in jobs] == [(0, "B"), (1, "B"), (2, "B"), (0, "A"), (2, "A"),
                                                 (0, "C"), (1, "C"), (2, "C")]
    plan["order"] = "seeds"
    path.write_text(yaml.safe_dump(plan))
    assert [(s, r["name"]) for s, r in plan_jobs(load_plan(str(path)))][:3] == [(0, "B"), (0, "A"), (0, "C")]
    plan["order"] = "random"
    path.write_text(yaml.safe_dump(plan))
    with pytest.raises(UserError, match="order 'random'"):
        load_plan(str(path))


def test_a_run_can_name_its_own_seeds(tmp_path):
    """``seeds`` on a run restricts it to those of the plan's seeds (seed-major job order), and a
    seed outside the plan's is an error naming the run."""
    from coirl.config import UserError
    from coirl.experiments.plan import load_plan, plan_jobs

    plan = {"dataroot": "d", "seeds": [0, 1, 2], "runs": [{"name": "A", "config": "a.yaml"},
                                                          {"name": "B", "config": "b.yaml", "seeds": [0, 2]}]}
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan))
    jobs = plan_jobs(load_plan(str(path)))
    assert [(s, r["name"]) for s, r in jobs] == [(0, "A"), (0, "B"), (1, "A"), (2, "A"), (2, "B")]
    plan["runs"][1]["seeds"] = [3]
    path.write_text(yaml.safe_dump(plan))
    with pytest.raises(UserError, match="run 'B': seeds \\[3\\] must be among"):
        load_plan(str(path))
