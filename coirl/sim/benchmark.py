"""The closed-loop benchmark's statistics: means with bootstrap intervals, and the failure taxonomy.

Input: per seed (a run of ``coirl sim``: one checkpoint, or one seed of a baseline), the
per-scene metrics of :func:`coirl.sim.metrics.scene_metrics` (``{scene: metrics}``).

**Means and intervals** (:func:`bootstrap_ci`, :func:`metric_table`). The point estimate of a
metric is the mean over seeds of its mean over the seed's scenes (every seed and, within a seed,
every scene counts once). Its interval is the percentile interval of the same statistic over
``n_boot`` two-level bootstrap resamples: draw the seeds with replacement, then within each
drawn seed its scenes with replacement (so both the scene sample and the seed spread widen it),
with a fixed RNG seed (the same numbers on every run).

**Failure taxonomy** (:func:`scene_failures`, :func:`taxonomy`): what kind of driver a planner
is, from the sim's events. A scene has every class that happened in it:

==============================  ==========================================================
collision_leader                at-fault collision with a vehicle ahead in the ego's path:
                                heading within :data:`LEADER_MAX_HEADING_DEG` of the ego's,
                                centre ahead of the ego's, and 1 s before the contact
                                (``metrics.BEFORE_CONTACT_S``) already ahead and laterally
                                overlapping the ego box (``|lat| < (ego width + its
                                width) / 2``)
collision_crossing_or_cut_in    at-fault collision with any other moving or stalled vehicle
                                (crossing, oncoming, cutting in, side by side)
collision_pedestrian            at-fault collision with a pedestrian (``human.*``)
collision_static                at-fault collision with a static object: barriers, cones
                                (``movable_object.*``) and parked cars
offroad_curve                   the ego box left the drivable area where the route's
                                ``|kappa| >= CURVE_KAPPA`` (within 10 m of the point)
offroad_straight                left it elsewhere
stalled                         EP below :data:`STALL_EP` without an at-fault collision
==============================  ==========================================================

Shares are of scenes (pooled as the means: per seed, then the mean over seeds). ``first``
counts each scene once, by its earliest failure (collision or leaving the road, by time;
stalled when neither; ``none`` when nothing failed): these shares sum to 1.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from coirl.config import UserError
from coirl.geometry import EGO_WIDTH
from coirl.sim.metrics import STATIC_PREFIX, SUMMARY_KEYS

METRIC_LABELS = {"pdms": "PDMS", "nc": "NC", "dac": "DAC", "ep": "EP", "ttc": "TTC", "comfort": "C"}
COLLISION_CLASSES = ("collision_leader", "collision_crossing_or_cut_in", "collision_pedestrian", "collision_static")
FAILURE_CLASSES = (*COLLISION_CLASSES, "offroad_curve", "offroad_straight", "stalled")
LEADER_MAX_HEADING_DEG = 30.0  # a leader drives within this of the ego's heading
CURVE_KAPPA = 0.005  # 1/m: radius <= 200 m (the worlds' curves are 35-120 m, junction turns 6-12 m)
STALL_EP = 0.25  # ego progress below this (of the expert's) is "no progress"
PEDESTRIAN_PREFIX = "human."
N_BOOT = 2000
LEVEL = 0.95
BOOT_SEED = 0


def _per_seed_arrays(values: Sequence[Sequence[float]]) -> list[np.ndarray]:
    arrs = [np.asarray(v, float).reshape(-1) for v in values]
    if not arrs or any(len(a) == 0 for a in arrs):
        raise ValueError("bootstrap_ci: needs at least one seed, each with at least one scene")
    return arrs


def bootstrap_ci(values: Sequence[Sequence[float]], n_boot: int = N_BOOT, level: float = LEVEL,
                 seed: int = BOOT_SEED) -> tuple[float, float, float]:
    """(mean, low, high) of a metric over seeds and scenes (module docstring).

    Args:
        values: per seed, the per-scene values ``[n_s]`` (seeds may hold different numbers).
        n_boot: bootstrap resamples (>= 1).
        level: the interval's coverage (0.95: the 2.5 and 97.5 percentiles).
        seed: the RNG's seed.
    """
    arrs = _per_seed_arrays(values)
    if n_boot < 1 or not 0.0 < level < 1.0:
        raise ValueError(f"bootstrap_ci: n_boot must be >= 1 and level in (0, 1), got {n_boot}, {level}")
    mean = float(np.mean([a.mean() for a in arrs]))
    rng = np.random.default_rng(seed)
    S = len(arrs)
    picks = rng.integers(S, size=(n_boot, S))  # [B, S]: the seeds of each resample
    slot_means = np.empty((n_boot, S))
    for i in range(S):
        for j, a in enumerate(arrs):
            rows = np.flatnonzero(picks[:, i] == j)
            if len(rows):
                slot_means[rows, i] = a[rng.integers(len(a), size=(len(rows), len(a)))].mean(1)
    stat = slot_means.mean(1)
    lo, hi = np.percentile(stat, [50 * (1 - level), 50 * (1 + level)])
    return mean, float(lo), float(hi)


def metric_table(per_seed: Sequence[dict[str, dict]], n_boot: int = N_BOOT, level: float = LEVEL,
                 seed: int = BOOT_SEED) -> dict[str, dict[str, float]]:
    """``{metric: {"mean", "ci_low", "ci_high"}}`` for PDMS, NC, DAC, EP, TTC, C from per seed
    ``{scene: metrics}`` (:func:`bootstrap_ci`, one RNG seed per metric: the same resamples)."""
    out = {}
    for k in SUMMARY_KEYS:
        m, lo, hi = bootstrap_ci([[s[k] for s in scenes.values()] for scenes in per_seed], n_boot, level, seed)
        out[k] = {"mean": m, "ci_low": lo, "ci_high": hi}
    return out


def collision_class(ev: dict) -> str | None:
    """The taxonomy class of one collision event (:func:`coirl.sim.metrics.collisions`), None
    when the ego is not at fault."""
    if not ev["at_fault"]:
        return None
    cat = ev["category"]
    if cat.startswith(PEDESTRIAN_PREFIX):
        return "collision_pedestrian"
    if cat.startswith(STATIC_PREFIX) or ev.get("agent_parked", False):
        return "collision_static"
    overlap = (EGO_WIDTH + float(ev["agent_width"])) / 2
    leader = (abs(ev["rel_heading_deg"]) <= LEADER_MAX_HEADING_DEG and ev["rel_lon_m"] > 0
              and ev["before_lon_m"] > 0 and abs(ev["before_lat_m"]) < overlap)
    return "collision_leader" if leader else "collision_crossing_or_cut_in"


def scene_failures(m: dict, stall_ep: float = STALL_EP, curve_kappa: float = CURVE_KAPPA) -> tuple[list[str], str]:
    """(the scene's classes in :data:`FAILURE_CLASSES` order, its first failure) from its
    metrics (``collision_events``, ``offroad``, ``ep``); module docstring."""
    timed: list[tuple[int, str]] = []
    for ev in m.get("collision_events", []):
        c = collision_class(ev)
        if c is not None:
            timed.append((int(ev["step"]), c))
    off = m.get("offroad")
    if off is not None:
        timed.append((int(off["step"]), "offroad_curve" if off["route_abs_kappa"] >= curve_kappa else "offroad_straight"))
    found = {c for _, c in timed}
    if m["ep"] < stall_ep and not any(c in COLLISION_CLASSES for c in found):
        found.add("stalled")
    first = min(timed)[1] if timed else ("stalled" if "stalled" in found else "none")
    return [c for c in FAILURE_CLASSES if c in found], first


def annotate_failures(per_scene: dict[str, dict], **kw) -> None:
    """Add ``failures`` and ``first_failure`` (:func:`scene_failures`) to every scene's metrics."""
    for m in per_scene.values():
        m["failures"], m["first_failure"] = scene_failures(m, **kw)


def taxonomy(per_seed: Sequence[dict[str, dict]]) -> dict:
    """``{"share": {class: share of scenes}, "first": {class or "none": share}}`` from per seed
    ``{scene: metrics}`` with ``failures`` / ``first_failure`` (:func:`annotate_failures`), each
    the mean over seeds of the share of the seed's scenes."""
    if not per_seed or any(not s for s in per_seed):
        raise ValueError("taxonomy: needs at least one seed, each with at least one scene")
    share = {c: float(np.mean([np.mean([c in m["failures"] for m in s.values()]) for s in per_seed]))
             for c in FAILURE_CLASSES}
    first = {c: float(np.mean([np.mean([m["first_failure"] == c for m in s.values()]) for s in per_seed]))
             for c in (*FAILURE_CLASSES, "none")}
    return {"share": share, "first": first}


def benchmark(per_seed: Sequence[dict[str, dict]], n_boot: int = N_BOOT, level: float = LEVEL,
              seed: int = BOOT_SEED) -> dict:
    """The benchmark of one planner: metric means and intervals, and its taxonomy (per seed
    ``{scene: metrics}`` annotated by :func:`annotate_failures`)."""
    return {"seeds": len(per_seed), "scenes": [len(s) for s in per_seed], "n_boot": int(n_boot), "level": level,
            "boot_seed": seed, "metrics": metric_table(per_seed, n_boot, level, seed), "taxonomy": taxonomy(per_seed)}


def benchmark_runs(summaries: Sequence[str | Path], n_boot: int = N_BOOT, level: float = LEVEL,
                   seed: int = BOOT_SEED) -> dict:
    """:func:`benchmark` over several ``coirl sim`` runs, one per seed: their ``summary.json``
    files (or the folders holding them), whose ``per_scene`` carry the failures.

    Raises:
        UserError: a missing file, one without per-scene failures (written before the taxonomy),
            or runs on different scenes.
    """
    per_seed, scenes = [], None
    for p in summaries:
        f = Path(p) / "summary.json" if Path(p).is_dir() else Path(p)
        try:
            doc = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise UserError(f"{f}: cannot read a coirl sim summary ({err})") from None
        ps = doc.get("per_scene", {})
        if not ps or any("failures" not in m for m in ps.values()):
            raise UserError(f"{f}: its per_scene has no failures (written by an older coirl sim): re-run it")
        if scenes is not None and sorted(ps) != scenes:
            raise UserError(f"{f}: drove other scenes than {summaries[0]}: seeds must drive the same scenes")
        scenes = sorted(ps)
        per_seed.append(ps)
    if not per_seed:
        raise UserError("benchmark_runs: no summary given")
    return benchmark(per_seed, n_boot, level, seed)


def format_benchmark(b: dict) -> str:
    """Two short blocks: the metrics with their intervals, and the failure shares."""
    n = b["scenes"]
    head = (f"benchmark: {b['seeds']} seed(s) x {n[0] if len(set(n)) == 1 else n} scene(s); mean "
            f"[{b['level'] * 100:.0f} % bootstrap interval over scenes and seeds, {b['n_boot']} resamples]")
    rows = [head] + [f"  {METRIC_LABELS[k]:<5} {v['mean']:.3f} [{v['ci_low']:.3f}, {v['ci_high']:.3f}]"
                     for k, v in b["metrics"].items()]
    t = b["taxonomy"]
    rows.append("failures, share of scenes (first failure):")
    rows += [f"  {c:<30} {t['share'][c] * 100:5.1f} % ({t['first'][c] * 100:5.1f} %)" for c in FAILURE_CLASSES]
    rows.append(f"  {'none':<30} {'':7} ({t['first']['none'] * 100:5.1f} %)")
    return "\n".join(rows)
