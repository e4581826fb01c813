"""The statistics of a plan's verdicts: exact permutation tests over seeds, Holm's correction.

A verdict compares the per-seed values of two rows (``a``, ``b``: one float per seed) by the
difference of their means, ``mean(a) - mean(b)``. Its p-value is exact: every way of splitting
the pooled values into groups of ``len(a)`` and ``len(b)`` is enumerated (each split stands for
the same number of label permutations), and p is the share of splits whose absolute difference
of means is at least the observed one (two-sided; ties count). A row against a constant (a
deterministic baseline scored once) uses the sign-flip test of ``a - c``, equally exact.
The p-values of one document's verdicts are corrected together with Holm's step-down method.
"""

from __future__ import annotations

import math
from itertools import combinations, product

MAX_SPLITS = 1_000_000  # enumeration limit: C(24, 12) seeds would be 2.7 M splits


def _check(name: str, values: list[float]) -> None:
    if not values:
        raise ValueError(f"{name}: no values (a verdict needs at least one seed on each side)")


def _at_least(d: float, observed: float) -> bool:
    """``|d| >= |observed|`` up to float noise in the sums (so equal splits tie)."""
    return abs(d) >= abs(observed) - 1e-9 * max(1.0, abs(observed))


def permutation_p(a: list[float], b: list[float]) -> float:
    """Exact two-sided permutation p of ``mean(a) - mean(b)`` over the C(n_a + n_b, n_a) splits
    of the pooled values. ``a = [1, 2, 3], b = [4, 5, 6]``: the observed split and its mirror
    are the 2 most extreme of 20, p = 0.1."""
    _check("permutation_p: a", a)
    _check("permutation_p: b", b)
    pooled, k = [float(v) for v in (*a, *b)], len(a)
    n, splits = len(pooled), math.comb(len(a) + len(b), len(a))
    if splits > MAX_SPLITS:
        raise ValueError(f"permutation_p: {splits} splits of {len(a)} + {len(b)} values, more than {MAX_SPLITS} to enumerate")
    total = math.fsum(pooled)
    observed = math.fsum(pooled[:k]) / k - math.fsum(pooled[k:]) / (n - k)
    hits = 0
    for idx in combinations(range(n), k):
        s = math.fsum(pooled[i] for i in idx)
        hits += _at_least(s / k - (total - s) / (n - k), observed)
    return hits / splits


def sign_flip_p(a: list[float], c: float) -> float:
    """Exact two-sided p of ``mean(a) - c`` against a constant ``c``: the share of the 2^n sign
    patterns of ``a_i - c`` whose absolute mean is at least the observed one."""
    _check("sign_flip_p: a", a)
    if 2 ** len(a) > MAX_SPLITS:
        raise ValueError(f"sign_flip_p: {len(a)} values, 2^{len(a)} sign patterns are more than {MAX_SPLITS}")
    d = [float(v) - float(c) for v in a]
    observed = math.fsum(d) / len(d)
    hits = sum(_at_least(math.fsum(s * x for s, x in zip(signs, d)) / len(d), observed)
               for signs in product((1.0, -1.0), repeat=len(d)))
    return hits / 2 ** len(d)


PAIRED_DRAWS = 20_000  # Monte Carlo sign patterns of a paired test with more than 2^14 patterns
PAIRED_SEED = 0


def paired_sign_flip_p(a: list[float], b: list[float], draws: int = PAIRED_DRAWS, seed: int = PAIRED_SEED) -> float:
    """Two-sided p of ``mean(a - b)`` for paired values (one pair per scene: a planner's score
    and a baseline's on the same scene): the share of sign patterns of the differences whose
    absolute mean is at least the observed one. Exact over all 2^n patterns up to n = 14; else
    ``(1 + hits) / (1 + draws)`` over ``draws`` random patterns (a fixed RNG seed, so the same p
    every time; never below ``1 / (1 + draws)``). Pairs with a zero difference count as either sign."""
    import numpy as np

    if len(a) != len(b):
        raise ValueError(f"paired_sign_flip_p: {len(a)} values against {len(b)}: a paired test needs one pair each")
    d = [float(x) - float(y) for x, y in zip(a, b)]
    if len(d) <= 14:
        return sign_flip_p(d, 0.0)
    d_arr = np.asarray(d)
    observed = abs(d_arr.mean())
    signs = np.random.default_rng(seed).choice((-1.0, 1.0), size=(draws, len(d)))
    means = np.abs(signs @ d_arr) / len(d)
    hits = int(np.sum(means >= observed - 1e-9 * max(1.0, observed)))
    return (1 + hits) / (1 + draws)


def smallest_p(n_a: int, n_b: int | None = None) -> float:
    """The smallest p these exact tests can return: ``2 / C(n_a + n_b, n_a)`` for equal groups
    (the extreme split and its mirror tie), ``1 / C(...)`` for unequal ones, ``2 / 2^n_a``
    against a constant (``n_b`` None). 3 seeds against 3: 0.1, so nothing is below 0.05."""
    if n_b is None:
        return 2.0 / 2 ** n_a
    return (2.0 if n_a == n_b else 1.0) / math.comb(n_a + n_b, n_a)


def seeds_needed(alpha: float, m: int, limit: int = 100) -> int | None:
    """The fewest seeds per row (n against n) for which the exact test's smallest p passes the
    first step of Holm's method over ``m`` comparisons (``smallest_p(n, n) * m < alpha``); None
    beyond ``limit``. alpha 0.05: 4 seeds for one comparison (2 / 70), 8 for 148 (2 / 12870)."""
    return next((n for n in range(1, limit + 1) if smallest_p(n, n) * m < alpha), None)


def holm(pvalues: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the input order: the i-th smallest of m becomes
    ``max over j <= i of min(1, (m - j + 1) p_(j))`` (j, i counted from 1). A comparison is
    significant at level alpha when its adjusted p is below alpha; the family-wise error rate of
    the m comparisons is then at most alpha."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    out, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        out[i] = running
    return out
