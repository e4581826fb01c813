"""The ladder's report and runner bookkeeping (coirl/experiments/ladder_report.py, issue 30):
the paired sign-flip test over scenes, the ladder's tables and verdicts on constructed results
(every expected cell typed out), the diagnostics' share of the PDMS loss, and the runner's
diagnostic jobs (kept when finished, split by shard, only for finished rows)."""

from __future__ import annotations

import json

import pytest
import yaml

from coirl.config import UserError
from coirl.experiments.stats import PAIRED_DRAWS, paired_sign_flip_p, sign_flip_p

SCENES = ("s1", "s2", "s3")


def _scenes(pdms: tuple[float, ...], failures=((), (), ()), back=(None, None, None)) -> dict[str, dict]:
    return {sc: {"pdms": p, "nc": 1.0, "dac": 1.0, "ep": 1.0, "ttc": 1.0, "comfort": 1.0, "failures": list(f),
                 "first_failure": f[0] if f else "none", "steered_back": b, "route_offsets_m": [0.0] * 4}
            for sc, p, f, b in zip(SCENES, pdms, failures, back)}


def _run(name: str, seed: int, pdms: tuple[float, ...], **kw) -> dict:
    per_scene = _scenes(pdms, **kw)
    return {"name": name, "seed": seed, "steps": 300, "seconds": 1.0, "ckpt": f"{name}-{seed}.ckpt",
            "sim": {"pdms": sum(pdms) / len(pdms), "per_scene": per_scene}}


LADDER = {"rows": ["expert_tracked", "A", "B", "cv"],
          "comparisons": [{"label": "what A costs", "a": "A", "b": "B"},
                          {"label": "what the log costs", "a": "expert_tracked", "b": "A"}],
          "decomposition": {"ceiling": "expert_tracked", "middle": "B", "floor": "A"},
          "diagnostics": {"row": "A", "variants": [{"name": "oracle command", "args": ["--command", "log"]}]}}


def _doc() -> dict:
    # A: every scene 0.2 + 0.01 seed; B: 0.5 + 0.01 seed (separated: p = 2 / 252); the variant lifts A by 0.3
    results = [_run("A", s, (0.2 + 0.01 * s,) * 3, failures=(("offroad_curve",), ("collision_leader", "stalled"), ()))
               for s in range(5)]
    results += [_run("B", s, (0.5 + 0.01 * s,) * 3) for s in range(5)]
    diags = [{"row": "A", "seed": s, "variant": LADDER["diagnostics"]["variants"][0],
              "sim": {"per_scene": _scenes((0.5 + 0.01 * s,) * 3, back=(True, False, None))}} for s in range(5)]
    base = {"expert_tracked": {"per_scene": _scenes((0.8, 0.8, 0.8))}, "cv": {"per_scene": _scenes((0.0, 0.0, 0.3))}}
    plan = {"dataroot": "d", "seeds": list(range(5)), "runs": [{"name": "A"}, {"name": "B"}],
            "test_world": {"dataroot": "dev", "seed": 101}, "sim": {"scenes": "all", "baselines": ["expert_tracked", "cv"]},
            "ladder": LADDER, "sections": ["ladder", "ladder_verdicts", "diagnostics"]}
    return {"plan": plan, "plan_file": "p.yaml", "results": results, "test_world_baselines": base, "diagnostics": diags,
            "command": "coirl experiments", "date": "today", "seconds": 1.0, "machine": "m", "longtail": []}


def test_paired_sign_flip_is_exact_up_to_14_pairs_and_monte_carlo_beyond():
    assert paired_sign_flip_p([1.0, 2.0, 3.0], [0.0, 0.0, 0.0]) == sign_flip_p([1.0, 2.0, 3.0], 0.0) == 0.25
    assert paired_sign_flip_p([3.0, 1.0], [1.0, 2.0]) == 1.0  # d = (2, -1): |mean| 0.5, every pattern >= 0.5
    # 20 pairs all 1 apart: only the all-plus and all-minus patterns (2 / 2^20) reach it, none drawn
    assert paired_sign_flip_p([1.0] * 20, [0.0] * 20) == 1.0 / (1 + PAIRED_DRAWS)
    assert paired_sign_flip_p([0.1, -0.1] * 10, [0.0] * 20) == 1.0  # observed mean 0: every pattern ties
    assert paired_sign_flip_p([1.0] * 20, [0.0] * 20) == paired_sign_flip_p([1.0] * 20, [0.0] * 20)  # fixed RNG
    with pytest.raises(ValueError, match="one pair each"):
        paired_sign_flip_p([1.0, 2.0], [1.0])


def test_ladder_tables_verdicts_and_diagnostics_follow_the_numbers():
    from coirl.experiments.report import render_markdown

    md = render_markdown(_doc(), [])
    # seeds: per-seed means 0.20 .. 0.24 (mean 0.22); a deterministic baseline's interval has no width
    assert "| A | 5 | 0.220 [" in md and "| tracked expert | 1 | 0.800 [0.800, 0.800] |" in md
    assert "| constant velocity | 1 | 0.100 [0.000, 0.300] |" in md
    # taxonomy: A's scenes s1 (off-road on a curve), s2 (leader first, and stalled), s3 (none)
    assert "| A | 33 (33) | 0 (0) | 0 (0) | 0 (0) | 33 (33) | 0 (0) | 33 (0) | 33 |" in md
    # three comparisons in the family: A vs B over seeds (2 / 252), tracked expert vs A paired
    # over 3 scenes (2 / 8 = 0.25), the variant vs A paired over 3 scenes (0.25)
    assert "| what A costs | A vs B | seeds (permutation) | lower by 0.300 | 0.008 | 0.024 | lower |" in md
    assert ("| what the log costs | tracked expert vs A | scenes (paired sign flip) | higher by 0.580 | 0.250 | 0.500 |"
            " no significant difference |") in md
    assert "Holm over 3" in md
    assert "- What A costs: A 0.220 against B 0.520 PDMS, a difference of -0.300; significant after the correction" in md
    # A loses 0.8 - 0.22 = 0.58; B still loses 0.8 - 0.52 = 0.28 (48 %), 0.30 (52 %) lies between B and A
    assert ("- Of the 0.580 PDMS A loses against tracked expert (0.220 against 0.800), 0.280 (48 %) is still lost by B "
            "(0.520), and +0.300 (52 %) lies between B and A.") in md
    # the diagnostic: gain 0.3 on every seed; gap to the tracked expert 0.8 - (0.2 + 0.01 s)
    shares = [0.3 / (0.6 - 0.01 * s) for s in range(5)]
    mean = sum(shares) / 5
    std = (sum((x - mean) ** 2 for x in shares) / 4) ** 0.5
    assert (f"| oracle command | `--command log` | 5 | 0.520 ± 0.016 | 0.300 ± 0.000 | {mean:.3f} ± {std:.3f} | "
            "50 % of 10 | higher by 0.300 | 0.250 | 0.500 |") in md


def test_ladder_fields_are_checked(tmp_path):
    from coirl.experiments.plan import load_plan

    plan = {k: v for k, v in _doc()["plan"].items() if k != "sections"}
    plan["runs"] = [{"name": "A", "config": "a.yaml"}, {"name": "B", "config": "b.yaml"}]

    def check(p: dict, match: str) -> None:
        path = tmp_path / "plan.yaml"
        path.write_text(yaml.safe_dump(p))
        with pytest.raises(UserError, match=match):
            load_plan(str(path))

    check({**plan, "ladder": {**LADDER, "rows": ["A", "C"]}}, r"ladder.rows\[1\]: 'C' is neither")
    check({**plan, "ladder": {**LADDER, "comparisons": [{"label": "x", "a": "A", "b": "expert"}]}},
          r"ladder.comparisons\[0\].b")
    check({**plan, "ladder": {**LADDER, "decomposition": {"ceiling": "expert", "middle": "A", "floor": "B"}}},
          "ladder.decomposition.ceiling")
    check({**plan, "ladder": {**LADDER, "diagnostics": {"row": "cv", "variants": [{"name": "v"}]}}},
          "ladder.diagnostics.row")
    check({**plan, "ladder": {**LADDER, "diagnostics": {**LADDER["diagnostics"], "seeds": [9]}}},
          "ladder.diagnostics.seeds")
    check({**plan, "sim": {"baselines": ["cv"]}, "ladder": {"rows": ["A"], "diagnostics": LADDER["diagnostics"]}},
          "needs the tracked expert")


def test_runner_runs_each_diagnostic_once_for_finished_rows_by_shard(tmp_path, monkeypatch):
    import coirl.experiments.runner as ex

    sims: list[tuple] = []

    def fake_fit(plan, run, seed, out, extra):
        return {**_run(run["name"], seed, (0.3, 0.3, 0.3)), "config": run["config"],
                "test": {"il": {"L2_avg": 1.0, "Col_avg": 1.0}}, "test_json": "", "diagnostics": [], "competition": None}

    def fake_sim(plan, ckpt, out, planner="model", args=()):
        sims.append((ckpt, planner, tuple(args)))
        return {"pdms": 0.5, "per_scene": _scenes((0.5, 0.5, 0.5))}

    monkeypatch.setattr(ex, "_fit_and_test", fake_fit)
    monkeypatch.setattr(ex, "sim_on_world", fake_sim)
    monkeypatch.setattr(ex, "write_plots", lambda results, out: [])
    variants = [{"name": "oracle", "args": ["--command", "log"]}, {"name": "left", "args": ["--start_offset=0.75,4"]}]
    plan = {"dataroot": "d", "seeds": [0, 1], "runs": [{"name": "A", "config": "a.yaml"}, {"name": "B", "config": "b.yaml"}],
            "test_world": {"dataroot": "dev"}, "sim": {"baselines": ["expert_tracked", "cv"]},
            "ladder": {"rows": ["A"], "diagnostics": {"row": "A", "variants": variants}}}
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan))
    out = tmp_path / "out"
    # shard 1 of 2 trains jobs 1 and 3 (B seed 0, B seed 1): A has not finished, so no diagnostic runs
    ex.run_plan(str(path), str(out), shard=(1, 2))
    assert sims == []
    ex.run_plan(str(path), str(out), shard=(0, 2))  # A's seeds finish: its diagnostic jobs 0 and 2 (seed-major)
    assert sims == [("A-0.ckpt", "model", ("--command", "log")), ("A-1.ckpt", "model", ("--command", "log"))]
    sims.clear()
    doc = ex.run_plan(str(path), str(out))  # the collecting run: the other two, then the baselines
    assert sims == [("A-0.ckpt", "model", ("--start_offset=0.75,4",)), ("A-1.ckpt", "model", ("--start_offset=0.75,4",)),
                    (None, "expert_tracked", ()), (None, "cv", ())]
    assert sorted((d["variant"]["name"], d["seed"]) for d in doc["diagnostics"]) == [
        ("left", 0), ("left", 1), ("oracle", 0), ("oracle", 1)]
    sims.clear()
    ex.run_plan(str(path), str(out))  # everything finished: nothing runs again
    assert sims == []
    assert len(json.loads((out / "results.json").read_text())["diagnostics"]) == 4


def test_final_world_is_driven_once_and_only_after_every_run(tmp_path, monkeypatch):
    """``--final``: refused while a run is missing; then every checkpoint and baseline is driven
    on the final world (generated by that call), once; the document says which world gave what."""
    import coirl.experiments.runner as ex
    from coirl.experiments.plan import load_plan

    sims: list[tuple] = []
    made: list[str] = []

    def fake_sim(plan, ckpt, out, planner="model", args=()):
        sims.append((plan["test_world"]["dataroot"], ckpt, planner))
        return {"pdms": 0.4, "per_scene": _scenes((0.4, 0.4, 0.4))}

    monkeypatch.setattr(ex, "sim_on_world", fake_sim)
    monkeypatch.setattr(ex, "ensure_world", lambda plan, world: made.append(world["dataroot"]) and False)
    monkeypatch.setattr(ex, "write_plots", lambda results, out: [])
    plan = {**{k: v for k, v in _doc()["plan"].items() if k != "ladder"}, "ladder": {"rows": ["A", "cv"]},
            "runs": [{"name": "A", "config": "a.yaml"}, {"name": "B", "config": "b.yaml"}],
            "final_world": {"dataroot": "final", "seed": 202}, "sections": ["ladder", "ladder_final"]}
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan))
    out = tmp_path / "out"
    out.mkdir()
    doc = {**_doc(), "plan": plan, "plan_file": str(path), "complete": True}
    doc["results"] = [r for r in doc["results"] if not (r["name"] == "B" and r["seed"] == 4)]
    (out / "results.json").write_text(json.dumps(doc))
    with pytest.raises(UserError, match=r"only after every run .*\('B', 4\)"):
        ex.run_final(str(path), str(out))
    assert sims == [] and made == []
    doc["results"] = _doc()["results"]
    (out / "results.json").write_text(json.dumps(doc))
    ex.run_final(str(path), str(out))
    assert made == ["final"]
    assert sims == [("final", f"{n}-{s}.ckpt", "model") for n in "AB" for s in range(5)] + [
        ("final", None, "expert_tracked"), ("final", None, "cv")]
    md = (out / "results.md").read_text()
    assert "## The ladder: closed loop on the final world" in md and "| A | 5 | 0.400 [0.400, 0.400] |" in md
    assert "The final world `final` (seed 202) was driven by `--final` on" in md and "was generated by that call." in md
    sims.clear()
    ex.run_final(str(path), str(out))  # a second call drives nothing again
    assert sims == []
    # the final world must be a world of its own
    for fw, match in (({"dataroot": "dev", "seed": 5}, "is the training or the development world"),
                      ({"dataroot": "f2", "seed": 101}, "is the development world's"), ({"dataroot": "f3"}, "a seed")):
        path.write_text(yaml.safe_dump({**plan, "final_world": fw}))
        with pytest.raises(UserError, match=match):
            load_plan(str(path))


def _fake_fit(calls: list):
    def fit(plan, run, seed, out, extra):
        calls.append((run["name"], seed))
        return {**_run(run["name"], seed, (0.3, 0.3, 0.3)), "config": run["config"], "commit": "c0",
                "test": {"il": {"L2_avg": 1.0, "Col_avg": 1.0}}, "test_json": "", "diagnostics": [], "competition": None}
    return fit


def test_reuse_takes_another_plans_rows_only_when_they_were_trained_with_this_spec(tmp_path, monkeypatch):
    """``reuse``: a row another plan trained with the same spec (its name aside) is taken, renamed
    and marked, not trained again; another spec is refused; unknown rows are refused."""
    import coirl.experiments.runner as ex
    from coirl.experiments.plan import load_plan

    calls: list = []
    monkeypatch.setattr(ex, "_fit_and_test", _fake_fit(calls))
    monkeypatch.setattr(ex, "write_plots", lambda results, out: [])
    first = {"dataroot": "d", "seeds": [0, 1], "runs": [{"name": "X", "config": "a.yaml", "args": ["--k", "1"]}]}
    (tmp_path / "first.yaml").write_text(yaml.safe_dump(first))
    ex.run_plan(str(tmp_path / "first.yaml"), str(tmp_path / "one"))
    assert calls == [("X", 0), ("X", 1)]
    calls.clear()
    second = {"dataroot": "d", "seeds": [0, 1, 2],
              "runs": [{"name": "Y", "config": "a.yaml", "args": ["--k", "1"]}, {"name": "Z", "config": "b.yaml"}],
              "reuse": [{"from": str(tmp_path / "one"), "rows": {"Y": "X"}}]}
    (tmp_path / "second.yaml").write_text(yaml.safe_dump(second))
    doc = ex.run_plan(str(tmp_path / "second.yaml"), str(tmp_path / "two"))
    assert calls == [("Z", 0), ("Z", 1), ("Y", 2), ("Z", 2)]  # seed 2 of Y: the first plan has none
    y = {r["seed"]: r for r in doc["results"] if r["name"] == "Y"}
    assert y[0]["ckpt"] == "X-0.ckpt" and y[1]["ckpt"] == "X-1.ckpt" and y[2]["ckpt"] == "Y-2.ckpt"
    assert y[0]["reused_from"] == {"from": str(tmp_path / "one"), "name": "X", "commit": "c0"}
    assert "reused_from" not in y[2] and y[0]["spec"]["run"]["name"] == "Y"
    calls.clear()
    ex.run_plan(str(tmp_path / "second.yaml"), str(tmp_path / "two"))  # all finished: nothing runs
    assert calls == []
    second["runs"][0]["args"] = ["--k", "2"]  # another configuration under the reused name
    (tmp_path / "second.yaml").write_text(yaml.safe_dump(second))
    with pytest.raises(UserError, match="row 'X' seed 0 was trained with another spec"):
        ex.run_plan(str(tmp_path / "second.yaml"), str(tmp_path / "three"))
    second["reuse"] = [{"from": "one", "rows": {"W": "X"}}]
    (tmp_path / "second.yaml").write_text(yaml.safe_dump(second))
    with pytest.raises(UserError, match=r"reuse\[0\]\.rows: \['W'\] are not runs"):
        load_plan(str(tmp_path / "second.yaml"))


def test_final_world_rows_and_shards_drive_each_checkpoint_once(tmp_path, monkeypatch):
    """``final_world.rows`` limits ``--final`` to those rows; two shards split them, and the
    collecting call drives only the baselines, records the rows and the world's generation."""
    import coirl.experiments.runner as ex

    sims: list[tuple] = []

    def fake_sim(plan, ckpt, out, planner="model", args=()):
        sims.append((ckpt, planner))
        return {"pdms": 0.4, "per_scene": _scenes((0.4, 0.4, 0.4))}

    made: list[str] = []
    monkeypatch.setattr(ex, "sim_on_world", fake_sim)
    monkeypatch.setattr(ex, "ensure_world", lambda plan, world: bool(made) or made.append(world["dataroot"]) or False)
    monkeypatch.setattr(ex, "write_plots", lambda results, out: [])
    plan = {**{k: v for k, v in _doc()["plan"].items() if k != "ladder"}, "ladder": {"rows": ["A", "cv"]},
            "runs": [{"name": "A", "config": "a.yaml"}, {"name": "B", "config": "b.yaml"}],
            "final_world": {"dataroot": "final", "seed": 202, "rows": ["A"]}, "sections": ["ladder", "ladder_final"]}
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan))
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text(json.dumps({**_doc(), "plan": plan, "plan_file": str(path), "complete": True}))
    ex.run_final(str(path), str(out), shard=(1, 2))
    assert sims == [("A-1.ckpt", "model"), ("A-3.ckpt", "model")]
    ex.run_final(str(path), str(out), shard=(0, 2))
    assert sims[2:] == [("A-0.ckpt", "model"), ("A-2.ckpt", "model"), ("A-4.ckpt", "model")]
    assert made == ["final"]  # generated once, by the first shard
    assert "final" not in json.loads((out / "results.json").read_text())  # shards write only their own files
    sims.clear()
    doc = ex.run_final(str(path), str(out))
    assert sims == [(None, "expert_tracked"), (None, "cv")]
    assert sorted(r["seed"] for r in doc["results"] if r.get("final_sim")) == [0, 1, 2, 3, 4]
    assert all(not r.get("final_sim") for r in doc["results"] if r["name"] == "B")
    assert doc["final"]["rows"] == ["A"] and doc["final"]["existed_before"] is False
    assert doc["final"]["plan_rows"] == [r["name"] for r in plan["runs"]]  # rows added later are told apart
    with pytest.raises(UserError, match=r"final_world.rows: \['C'\] are not runs"):
        path.write_text(yaml.safe_dump({**plan, "final_world": {**plan["final_world"], "rows": ["C"]}}))
        ex.run_final(str(path), str(out))
