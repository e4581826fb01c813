"""Mutating a key line breaks at least one test (issue 29): the sign of the advantage, the
collision masks, the competition's thresholds.

Each mutation is applied to a copy of the package (tests/mutation_runner.py; the working tree is
never touched) and the few fast tests that guard its line are run on that copy: at least one
must fail. The unmutated copy runs every one of those tests first and must pass, so a broken
runner (wrong package imported, tests not found) cannot make a mutation look caught.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from tests.mutation_runner import mutate, package_copy, run_jobs


class Mutation(NamedTuple):
    """One textual mutation of ``path`` (a repository path) and the tests that must catch it."""

    path: str
    old: str
    new: str
    tests: tuple[str, ...]


# Each mutation costs a forked pytest run (2-7 s on 2 shared cores), so the set is kept to the lines
# the issue names. Also tried once and caught by the tests named: the z-score's sign
# (test_rl.py::test_pggs_is_zscored_returns), the PGGS release form's sign
# (test_fidelity.py::test_pggs_release_form_truncates_each_group_at_its_step), the agents'
# future-step mask (test_rewards.py::test_invalid_and_masked_agents_ignored) and the competition's
# winner (test_callbacks.py::test_decide_thresholds_are_inclusive).
MUTATIONS: dict[str, Mutation] = {
    # the sign of the advantage, where it is built and where the actor's loss reads it
    "advantage sign (ADCGS A_long)": Mutation(
        "coirl/rl/advantages.py", "a_long = target - v_s[:, None, None]", "a_long = v_s[:, None, None] - target",
        ("tests/test_rl.py::test_adcgs_target_and_advantage",)),
    "advantage sign into the ADCGS actor loss": Mutation(  # survived every RL test before issue 29
        "coirl/objective.py", 'return {"act": L.actor_loss(ro.logp, advantage), "cri": cri}, diag, advantage',
        'return {"act": L.actor_loss(ro.logp, -advantage), "cri": cri}, diag, advantage',
        ("tests/test_rl_side.py::test_the_actor_term_follows_the_advantage_computed_here[adcgs]",)),
    "policy-gradient sign (actor loss)": Mutation(
        "coirl/rl/losses.py", "return -_weighted_mean(advantage.detach() * logp, weight)",
        "return _weighted_mean(advantage.detach() * logp, weight)",
        ("tests/test_rl.py::test_actor_loss_value_and_detach",)),
    # the collision masks: the reward's and the metric's exemption of steps where the expert collides
    "reward collision mask (expert collisions)": Mutation(
        "coirl/rewards/terms.py", "hit = hit & ~hit_e  # [B, M, n]", "hit = hit  # [B, M, n]",
        ("tests/test_rewards.py::test_ignore_expert_collisions",)),
    "metric collision mask (expert collisions)": Mutation(
        "coirl/metrics/planning.py", "col = (plan_hit & ~expert_hit).to(pred.dtype)", "col = plan_hit.to(pred.dtype)",
        ("tests/test_metrics.py::test_step_where_expert_collides_is_excluded",)),
    # the competition's thresholds, inclusive (paper s.3.4: keep when D <= min_gap, replace when D >= max_gap)
    "competition keep threshold": Mutation(
        "callbacks/competition.py", "if gap <= min_gap:", "if gap < min_gap:",
        ("tests/test_callbacks.py::test_decide_thresholds_are_inclusive",)),
    "competition replace threshold": Mutation(
        "callbacks/competition.py", "return (REPLACE if gap >= max_gap else MERGE), winner",
        "return (REPLACE if gap > max_gap else MERGE), winner",
        ("tests/test_callbacks.py::test_decide_thresholds_are_inclusive",)),
}


def test_every_key_mutation_is_caught(tmp_path):
    guards = sorted({t for m in MUTATIONS.values() for t in m.tests})
    jobs = {"unmutated": (package_copy(tmp_path / "unmutated"), guards)}
    for i, (name, m) in enumerate(MUTATIONS.items()):
        copy = package_copy(tmp_path / f"m{i}")
        mutate(copy, m.path, m.old, m.new)  # the original text must occur exactly once
        jobs[name] = (copy, list(m.tests))
    results = run_jobs(jobs, timeout=120.0)
    base = results["unmutated"]
    assert base.returncode == 0, f"the unmutated copy fails its guard tests:\n{base.output[-3000:]}"
    ran = re.search(r"(\d+) passed", base.output)
    assert ran and int(ran.group(1)) >= len(guards) and "failed" not in base.output, base.output[-2000:]
    assert "modules from elsewhere: []" in base.output and "/unmutated/site/coirl/__init__.py" in base.output
    survivors = {name: r.output[-1500:] for name, r in results.items() if name != "unmutated" and r.returncode != 1}
    assert not survivors, "mutations not caught by a failing test (1 = a test failed):\n" + "\n".join(
        f"--- {name} (exit {results[name].returncode})\n{out}" for name, out in survivors.items())
    for name, r in results.items():
        assert "modules from elsewhere: []" in r.output, (name, r.output[-1500:])
