"""Verdicts of a results document: comparisons of rows over seeds, tested and corrected together.

A comparison is ``{"key", "a", "b", "c"}``: the per-seed values ``a`` of one row against those
of another (``b``) or against a constant ``c`` (a baseline scored once). :func:`family` tests
every measured comparison of the document (:mod:`coirl.experiments.stats`: the exact
permutation or sign-flip p) and corrects the p-values together with Holm's method; a verdict
then prints the measured direction ("lower by 0.057"), its p, and the adjusted p with the size
of the family it was corrected over. Significant means an adjusted p below the plan's ``alpha``.
"""

from __future__ import annotations

import statistics

from coirl.experiments.stats import PAIRED_DRAWS, holm, paired_sign_flip_p, permutation_p, sign_flip_p, smallest_p

ALPHA = 0.05  # a plan may set its own `alpha`
WANTS = ("lower", "higher", "not higher", "not lower")


def comparison(key: str, a: list[float], b: list[float] | None = None, c: float | None = None,
               paired: bool = False) -> dict:
    """One comparison: ``a`` against the values ``b`` or the constant ``c``; ``key`` names it
    uniquely in the document (section, rows and metric). ``paired``: ``a[i]`` and ``b[i]`` are
    one unit's two values (a scene's score under two planners), tested by the paired sign flip
    (:func:`coirl.experiments.stats.paired_sign_flip_p`) instead of the permutation over seeds."""
    return {"key": key, "a": list(a), "b": None if b is None else list(b), "c": c, "paired": bool(paired)}


def _p(c: dict) -> float:
    if c.get("paired"):
        return paired_sign_flip_p(c["a"], c["b"])
    return permutation_p(c["a"], c["b"]) if c["b"] is not None else sign_flip_p(c["a"], c["c"])


def _smallest(c: dict) -> float:
    if c.get("paired"):
        n = len(c["a"])
        return smallest_p(n) if n <= 14 else 1.0 / (1 + PAIRED_DRAWS)
    return smallest_p(len(c["a"]), None if c["b"] is None else len(c["b"]))


def measured(comp: dict) -> bool:
    return bool(comp["a"]) and (bool(comp["b"]) if comp["b"] is not None else comp["c"] is not None)


def family(comps: list[dict]) -> dict[str, dict]:
    """``key -> {"p", "holm", "m", "diff", "smallest"}`` for every measured comparison: the exact
    p, the Holm-adjusted p over all ``m`` of them, ``mean(a) - mean(b)`` (or ``- c``) and the
    smallest p the test could give with these seed counts."""
    comps = [c for c in comps if measured(c)]
    keys = [c["key"] for c in comps]
    if len(set(keys)) != len(keys):
        raise ValueError(f"verdicts: comparison keys repeat: {sorted(k for k in set(keys) if keys.count(k) > 1)}")
    ps = [_p(c) for c in comps]
    out = {}
    for c, p, adj in zip(comps, ps, holm(ps)):
        base = statistics.mean(c["b"]) if c["b"] is not None else float(c["c"])
        out[c["key"]] = {"p": p, "holm": adj, "m": len(ps), "diff": statistics.mean(c["a"]) - base,
                         "smallest": _smallest(c)}
    return out


def direction(diff: float) -> str:
    """The measured direction of ``mean(a) - mean(b)``: ``lower by 0.057``, ``higher by ...``, ``equal``."""
    if diff == 0:
        return "equal"
    return f"{'lower' if diff < 0 else 'higher'} by {abs(diff):.3f}"


def phrase(test: dict) -> str:
    """``lower by 0.057 (p = 0.200; Holm over 150: 1.000)``."""
    return f"{direction(test['diff'])} (p = {test['p']:.3f}; Holm over {test['m']}: {test['holm']:.3f})"


def significant(test: dict, alpha: float) -> bool:
    return test["holm"] < alpha


def judge(test: dict, alpha: float, words: tuple[str, str] = ("lower", "higher")) -> str:
    """``words[0]`` (significantly lower), ``words[1]`` (significantly higher), else
    ``no significant difference``."""
    if significant(test, alpha) and test["diff"] != 0:
        return words[0] if test["diff"] < 0 else words[1]
    return "no significant difference"


def met(test: dict, want: str, alpha: float) -> bool:
    """Whether a criterion holds: ``lower`` / ``higher`` need a significant difference that way;
    ``not higher`` / ``not lower`` hold unless there is a significant one the other way."""
    if want not in WANTS:
        raise ValueError(f"want {want!r}: one of {', '.join(WANTS)}")
    sig, d = significant(test, alpha), test["diff"]
    return {"lower": sig and d < 0, "higher": sig and d > 0, "not higher": not (sig and d > 0),
            "not lower": not (sig and d < 0)}[want]


def columns(m: int) -> list[str]:
    """The verdict columns of a table, for a family of ``m`` comparisons."""
    return ["measured", "p", f"Holm p (over {m})"]


def cells(test: dict) -> list[str]:
    """A comparison's verdict cells: ``lower by 0.057``, its p and its Holm-adjusted p."""
    return [direction(test["diff"]), f"{test['p']:.3f}", f"{test['holm']:.3f}"]


def table(head: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *("| " + " | ".join(r) + " |" for r in rows)]
