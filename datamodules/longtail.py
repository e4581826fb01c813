"""Prediction files and the paper's long-tail subsets (paper appendix, generalisation and long-tail).

Prediction file (JSON, written by the evaluation / predict step)::

    {
      "format": "coirl-predictions/1",
      "model": "<free text, e.g. the run or checkpoint name>",
      "actors": {
        "<actor name, e.g. il or rl>": {
          "<sample token>": {
            "plan": [[x, y] * 6],   # cumulative planned positions, lidar frame T, metres
            "l2":   [6 floats],     # per-step L2 error of the cumulative positions vs the expert
            "col":  [6 ints 0/1],   # per-step collision flags (raster protocol)
            "fut_valid": true       # the sample's fut_valid_flag
          }, ...
        }, ...
      }
    }

Subsets, each the UNION over the given files (so symmetric in their order),
reading from every file the actor named ``actor`` (default ``"il"``, the
deployed head; a file without it is an error):

- ``l2``: fut_valid and L2@1s > 0.3 and L2@2s > 0.6 and L2@3s > 1.0, with
  L2@k s = mean of ``l2[0:2k]`` (ST-P3 averaging);
- ``collision``: fut_valid and Col@3s > 0, i.e. any of ``col[0:6]`` set.

:func:`build_longtail` writes the tokens sorted, one per line, atomically.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from coirl.atomic import atomic_write_text
from .cache import DataError

FORMAT = "coirl-predictions/1"
N_STEPS = 6
L2_THRESHOLDS = {1: 0.3, 2: 0.6, 3: 1.0}


def make_entry(plan, l2, col, fut_valid: bool) -> dict:
    """One sample's prediction record (validated; plain lists)."""
    entry = {"plan": [[float(x), float(y)] for x, y in plan], "l2": [float(v) for v in l2],
             "col": [int(bool(c)) for c in col], "fut_valid": bool(fut_valid)}
    _check_entry(entry, "entry", "?")
    return entry


def write_predictions(path: str | Path, model: str, actors: dict[str, dict[str, dict]]) -> Path:
    """Write a prediction file atomically; ``actors`` = {actor: {token: entry}}."""
    obj = {"format": FORMAT, "model": str(model), "actors": actors}
    _validate(obj, Path(path))
    return atomic_write_text(path, json.dumps(obj, separators=(",", ":")))


def _check_entry(e: dict, where: str, token: str) -> None:
    if not isinstance(e, dict):
        raise DataError(f"{where}: token {token}: entry must be an object")
    for key in ("plan", "l2", "col", "fut_valid"):
        if key not in e:
            raise DataError(f"{where}: token {token}: missing field {key!r}")
    if len(e["plan"]) != N_STEPS or any(len(p) != 2 for p in e["plan"]):
        raise DataError(f"{where}: token {token}: 'plan' must be {N_STEPS} [x, y] pairs")
    for key in ("l2", "col"):
        if len(e[key]) != N_STEPS:
            raise DataError(f"{where}: token {token}: {key!r} must have {N_STEPS} values, got {len(e[key])}")
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in e["l2"]):
        raise DataError(f"{where}: token {token}: 'l2' has a non-finite or non-numeric value")
    if not isinstance(e["fut_valid"], bool):
        raise DataError(f"{where}: token {token}: 'fut_valid' must be true or false")


def _validate(obj: dict, path: Path) -> None:
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise DataError(f"{path}: not a prediction file (field 'format' must be {FORMAT!r})")
    actors = obj.get("actors")
    if not isinstance(actors, dict):
        raise DataError(f"{path}: field 'actors' must be an object {{actor: {{token: entry}}}}")
    for actor, entries in actors.items():
        if not isinstance(entries, dict):
            raise DataError(f"{path}: actors.{actor} must be an object {{token: entry}}")
        for tok, e in entries.items():
            _check_entry(e, f"{path}: actors.{actor}", tok)


def read_predictions(path: str | Path) -> dict:
    """Load and validate a prediction file (DataError naming the file and field)."""
    p = Path(path)
    if not p.exists():
        raise DataError(f"prediction file {p} not found")
    try:
        obj = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{p}: invalid JSON ({e.msg} at line {e.lineno})") from None
    _validate(obj, p)
    return obj


def l2_at(l2: list[float], seconds: int) -> float:
    """ST-P3 average: mean of the per-step L2 over steps 1..2k."""
    return sum(l2[: 2 * seconds]) / (2 * seconds)


def is_longtail(entry: dict, kind: str) -> bool:
    """Whether one prediction entry puts its sample in the ``kind`` subset."""
    if not entry["fut_valid"]:
        return False
    if kind == "l2":
        return all(l2_at(entry["l2"], k) > thr for k, thr in L2_THRESHOLDS.items())
    if kind == "collision":
        return any(entry["col"][:N_STEPS])
    raise DataError(f"--kind must be 'l2' or 'collision', got {kind!r}")


def longtail_tokens(pred_files: list[str], kind: str, actor: str = "il") -> list[str]:
    """Sorted union over ``pred_files`` of the tokens in the ``kind`` subset for ``actor``."""
    if kind not in ("l2", "collision"):
        raise DataError(f"--kind must be 'l2' or 'collision', got {kind!r}")
    if not pred_files:
        raise DataError("--pred: give at least one prediction file")
    tokens: set[str] = set()
    for f in pred_files:
        obj = read_predictions(f)
        if actor not in obj["actors"]:
            raise DataError(f"{f}: no actor {actor!r} (actors: {', '.join(sorted(obj['actors'])) or 'none'})")
        tokens |= {t for t, e in obj["actors"][actor].items() if is_longtail(e, kind)}
    return sorted(tokens)


def build_longtail(pred_files: list[str], kind: str, out: str, actor: str = "il") -> list[str]:
    """Write the ``kind`` long-tail subset's tokens to ``out`` (sorted, one per line); returns them."""
    tokens = longtail_tokens(pred_files, kind, actor)
    atomic_write_text(out, "".join(t + "\n" for t in tokens))
    return tokens
