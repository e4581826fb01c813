"""The experiment runner on a 2-config, 1-seed, few-step plan: JSON, Markdown and plots it writes."""

from __future__ import annotations

import json

import pytest
import yaml

from coirl.experiments import run_plan
from tests.conftest import REPO, TINY_YAML


def test_runner_writes_json_markdown_plots(tiny_world, tmp_path):
    import shutil

    other = tmp_path / "test_world"  # stands in for a second world (a copy: the test needs no new synthesis)
    shutil.copytree(tiny_world, other, ignore=shutil.ignore_patterns("cache"))
    plan = {
        "dataroot": str(tiny_world), "preset": "demo", "seeds": [0],
        "test_world": {"dataroot": str(other), "split": "val"}, "sim": {"scenes": "scene-0005"},
        "common": [TINY_YAML],
        "runs": [
            {"name": "LAW", "config": str(REPO / "configs/law.yaml")},
            {"name": "CoIRL-AD", "config": str(REPO / "configs/ablations/no_competition.yaml"),
             "args": ["--competition.mode", "exchange", "--competition.every_n_steps", "1",
                      "--competition.min_gap", "-1.0", "--competition.max_gap", "1.0e9"]},
        ],
        "longtail": {"baseline": "LAW", "model": "CoIRL-AD"},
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
    assert set(saved["test_world_baselines"]) == {"cv", "expert"}
    assert saved["test_world_baselines"]["expert"]["nc"] == 1.0
    md = (out / "results.md").read_text()
    assert "| CoIRL-AD: RL actor |" in md and "| LAW: IL actor |" in md and "## Long-tail subsets" in md
    assert "coirl experiments" in md and "tiny test plan" in md
    assert (out / "competition_wins.png").stat().st_size > 1000
    assert (out / "val_l2.png").stat().st_size > 1000
    assert_markdown_matches_json(md, saved)
    assert doc["results"][1]["test"] == coirl["test"]
    # re-rendering from results.json reproduces the document
    from coirl.experiments import render

    (out / "results.md").unlink()
    render(str(out))
    assert (out / "results.md").read_text() == md


def assert_markdown_matches_json(md: str, doc: dict) -> None:
    """Every number of the document's tables and claims is the JSON's, formatted by the report."""
    from coirl.callbacks.test_report import COLUMNS
    from coirl.experiments_report import ACTOR_LABEL, agg, competition_counts, convergence

    lines = md.splitlines()

    def row(label: str, section: str = "## Planners") -> list[str]:
        start = next(i for i, ln in enumerate(lines) if ln.startswith(section))
        hits = [ln for ln in lines[start:] if ln.startswith(f"| {label} |")]
        assert hits, f"no row {label!r} in results.md"
        return [c.strip() for c in hits[0].strip("|").split("|")][1:]

    for r in doc["results"]:
        for actor, summary in r["test"].items():
            label = f"{r['name']}: {ACTOR_LABEL.get(actor, 'baseline ' + actor)}"
            cells = row(label)
            same = [x for x in doc["results"] if x["name"] == r["name"]]
            assert cells[:len(COLUMNS)] == [agg([x["test"][actor][c] for x in same]) for c in COLUMNS]
        for actor, curve in r["val_curve"].items():
            a, b, pct = convergence(curve, r["steps"])
            cells = row(f"{r['name']} | {ACTOR_LABEL[actor]}", "## Budget: convergence")
            assert cells[1:4] == [agg([a]), agg([b]), agg([pct])]
        if r["competition"]:
            c = competition_counts(r["competition"])
            cells = row(f"{r['name']} | {r['seed']}", "## Competition")
            assert cells[1:7] == [str(c[k]) for k in ("comparisons", "keep", "merge", "replace", "wins_il", "wins_rl")]
            assert c["comparisons"] == c["keep"] + c["merge"] + c["replace"]
            assert c["wins_il"] + c["wins_rl"] == c["merge"] + c["replace"]  # a keep has no winner
    law, coirl = (agg([x["test"]["il"]["L2_avg"] for x in doc["results"] if x["name"] == n]) for n in ("LAW", "CoIRL-AD"))
    claim = [ln for ln in lines if ln.startswith("- CoIRL-AD beats LAW in-city")]
    assert claim and f"L2 avg {coirl} vs {law} m" in claim[0]
    assert any(w in claim[0] for w in ("**reproduced**", "**not reproduced**", "**within seed spread**"))
    for a in doc["plan"].get("ablations") or []:  # the plan's comparisons, not names in the code
        assert any(ln.startswith(f"- {a['question']} (IL actors, {a['full']} vs {a['ablated']})") for ln in lines)
    for base, rows in (doc["plan"].get("baselines") or {}).items():
        assert all(any(ln.startswith(f"- {n} IL actor vs {base}:") for ln in lines) for n in rows)
    assert any(r["n_tokens"] > 0 for r in doc["longtail"])
    for r in doc["longtail"]:
        if not r["test"]:  # an empty subset (no collision at 3 s of either model, say): no row
            assert r["n_tokens"] == 0
            continue
        cells = row(f"{r['name']}: IL actor", "## Long-tail subsets")
        assert cells[3] == agg([x["test"]["il"]["L2_avg"] for x in doc["longtail"] if x["name"] == r["name"]])


def test_verdicts_follow_the_seed_spread():
    from coirl.experiments_report import verdict

    assert verdict([1.0, 1.2], [2.0, 2.2]) == "reproduced"
    assert verdict([2.0, 2.2], [1.0, 1.2]) == "not reproduced"
    assert verdict([1.0, 1.4], [1.1, 1.3]) == "within seed spread"  # gap 0.0 < std 0.28
    assert verdict([1.0], [1.5]) == "reproduced" and verdict([], [1.0]) == "not measured"


def test_runner_resumes_keeping_finished_runs(tmp_path, monkeypatch):
    """An interrupted plan continues where it stopped: results.json holds every finished (run,
    seed) as soon as it ends, a rerun keeps those whose settings match and runs the rest."""
    import coirl.experiments as ex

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
    calls.clear()
    ex.run_plan(str(plan_file), str(out), fresh=True)
    assert len(calls) == 4


def _fake_run(name: str, seed: int, col: float, l2: float, pdms: float, at_fault: int) -> dict:
    tw = {"il": {"Col_avg": col, "L2_avg": l2, **{f"Col_steps{p}": col for p in ("12", "34", "56")},
                 **{f"L2_steps{p}": l2 for p in ("12", "34", "56")}}}
    hist = [{"step": s, "sigma_floor_share": 0.5, "vref_std_step1": 0.1, "return_std_step1": 0.4,
             "collision_signal_step1": 0.2, "adv_corr_pggs": 0.9, "sigma_step1": 0.3, "wm_error_il": 0.01,
             "wm_error_rl": 0.02} for s in (100, 500, 600)]
    comp = {"history": [{"step": 100, "score_il": -1.0, "score_rl": -0.5, "winner": "rl", "action": "replace",
                         "exchanged": True, "score_il_after": -0.5, "score_rl_after": -0.5}]}
    return {"name": name, "seed": seed, "test_world": tw, "diagnostics": hist, "competition": comp,
            "sim": {"pdms": pdms, "nc": 1.0, "dac": 1.0, "ep": 0.9, "collisions": at_fault, "at_fault_collisions": at_fault}}


def test_rl_report_goal_and_tables_follow_the_numbers():
    from coirl import rl_report

    results = [_fake_run("LAW", s, col=5.0 + 0.1 * s, l2=2.0, pdms=0.30 + 0.01 * s, at_fault=5) for s in range(3)]
    results += [_fake_run("good", s, col=3.0 + 0.1 * s, l2=2.0 + 0.01 * s, pdms=0.50, at_fault=2) for s in range(3)]
    results += [_fake_run("worse", s, col=5.0, l2=2.5, pdms=0.31, at_fault=5) for s in range(3)]
    doc = {"plan": {"test_world": {"dataroot": "t"}, "rl_report": {"baseline": "LAW", "goal_rows": ["good", "worse"],
                                                                     "control": {"rl": "good", "imitator": "worse"}}},
           "results": results, "test_world_baselines": {"cv": {"pdms": 0.4, "nc": 0.5, "dac": 0.5, "ep": 0.9,
                                                               "collisions": 9, "at_fault_collisions": 8}}}
    goal = rl_report.goal(doc)
    assert "**Goal met.**" in goal[0] and goal[0].startswith("- good")
    assert "**Goal not met.**" in goal[1] and "L2 avg 2.500 ± 0.000 vs 2.000 ± 0.000: not met" in goal[1]
    assert goal[-1] == "- Rows that meet the goal: good."
    text = "\n".join(rl_report.sections(doc))
    assert "| good | IL actor | 2.010 ± 0.010 | 3.100 ± 0.100 |" in text
    assert "| constant velocity | 0.400 |" in text
    inst = [ln for ln in text.splitlines() if ln.startswith("| good |") and "0.250" in ln]
    assert inst  # V_ref / R std = 0.1 / 0.4 over the last 20 %
    assert "| good | 0 | 1 | 1 | 0 | +0.50 |" in text  # one exchange into the IL actor, its score +0.5
    assert any(ln.startswith("- test-world Col avg (IL): good") and "differs by -1.900" in ln
               for ln in rl_report.control(doc))
    doc["plan"]["rl_report"]["control"] = [{"rl": "good", "imitator": "worse"}, {"rl": "LAW", "imitator": "worse"}]
    lines = rl_report.control(doc)
    assert len(lines) == 6 and lines[3].startswith("- test-world Col avg (IL): LAW 5.100 ± 0.100 vs worse 5.000")


def test_rl_report_mechanisms_compare_each_row_with_the_observer():
    """A mechanism row's line names its own arguments, the RL actor's test-world change against the
    observer's (with the seed spread) and only the instruments that moved beyond the spread."""
    from coirl import rl_report

    def run(name, seed, rl_col, floor, args):
        r = _fake_run(name, seed, col=4.0, l2=2.0, pdms=0.3, at_fault=3)
        r["test_world"]["rl"] = {"Col_avg": rl_col + 0.1 * seed, "Col_steps56": rl_col, "L2_avg": 2.0}
        for h in r["diagnostics"]:
            h["sigma_floor_share"] = floor + 0.01 * seed
        r["spec"] = {"run": {"args": ["--competition.mode", "observe", *args]}}
        return r

    results = [run("observer", s, 4.0, 0.5, []) for s in range(3)]
    results += [run("sigma", s, 3.0, 0.0, ["--model.sigma_bound", "offset"]) for s in range(3)]
    doc = {"plan": {"rl_report": {"observer": "observer", "mechanisms": ["sigma", "missing"]}}, "results": results}
    (line,) = rl_report.mechanisms(doc)
    assert line.startswith("- **sigma** (`--model.sigma_bound offset`): ")
    assert "RL actor Col avg 3.100 ± 0.100 vs 4.100 ± 0.100: lower by 1.000 (spread 0.100)" in line
    assert "L2 avg 2.000 ± 0.000 vs 2.000 ± 0.000: within seed spread" in line
    assert line.endswith("Instruments moved beyond the spread: sigma at floor (share) 0.510 ± 0.010 -> 0.010 ± 0.010.")


def test_a_run_can_name_its_own_seeds(tmp_path):
    """``seeds`` on a run restricts it to those of the plan's seeds (seed-major job order), and a
    seed outside the plan's is an error naming the run."""
    from coirl import experiments as ex
    from coirl.config import UserError

    plan = {"dataroot": "d", "seeds": [0, 1, 2], "runs": [{"name": "A", "config": "a.yaml"},
                                                          {"name": "B", "config": "b.yaml", "seeds": [0, 2]}]}
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan))
    jobs = ex.plan_jobs(ex.load_plan(str(path)))
    assert [(s, r["name"]) for s, r in jobs] == [(0, "A"), (0, "B"), (1, "A"), (2, "A"), (2, "B")]
    plan["runs"][1]["seeds"] = [3]
    path.write_text(yaml.safe_dump(plan))
    with pytest.raises(UserError, match="run 'B': seeds \\[3\\] must be among"):
        ex.load_plan(str(path))
