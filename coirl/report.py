"""The paper's results table and the test JSON (summary + per-sample predictions).

The per-sample part follows the prediction-file format that
``coirl data longtail`` reads (:mod:`coirl.datamodules.longtail`).
"""

from __future__ import annotations

import json
from typing import Any

from coirl.datamodules.atomic import atomic_write_text
from coirl.datamodules.longtail import FORMAT as PREDICTIONS_FORMAT

COLUMNS = ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "Col_1s", "Col_2s", "Col_3s", "Col_avg", "L2xCol")
ROW_NAMES = {
    "il": "IL actor",
    "rl": "RL actor",
    "const_vel": "baseline: constant velocity",
    "mean_cmd": "baseline: mean trajectory per command",
}


def format_table(table: dict[str, dict[str, float]], deploy: str | None = None) -> str:
    """Rows: model or actor; columns: L2 (m) 1s/2s/3s/avg, Col (%) 1s/2s/3s/avg, L2 x Col."""
    head = f"{'planner':<40}" + "".join(f"{c:>9}" for c in COLUMNS)
    lines = [head, "-" * len(head)]
    order = [k for k in ("il", "rl") if k in table] + [k for k in table if k not in ("il", "rl")]
    for name in order:
        row = table[name]
        label = ROW_NAMES.get(name, name) + (" (deployed)" if name == deploy else "")
        lines.append(f"{label:<40}" + "".join(f"{row.get(c, float('nan')):>9.3f}" for c in COLUMNS))
    for base, what in (("mean_cmd", "the mean trajectory per command"), ("const_vel", "constant velocity")):
        if base not in table:
            continue
        for name in ("il", "rl"):
            if name in table:
                beats = table[name]["L2_avg"] < table[base]["L2_avg"]
                lines.append(
                    f"{ROW_NAMES[name]} {'beats' if beats else 'does not beat'} {what} on L2 avg "
                    f"({table[name]['L2_avg']:.3f} vs {table[base]['L2_avg']:.3f} m)"
                )
    n = next(iter(table.values()), {}).get("count")
    if n is not None:
        lines.append(f"samples (fut_valid): {int(n)}")
    return "\n".join(lines)


def _jsonable(v: Any) -> Any:
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return str(v)


def write_test_json(path: str, table: dict, records: dict, model: str, hparams: dict | None = None) -> None:
    """Summary table + per-actor per-sample predictions (longtail format)."""
    doc = {
        "format": PREDICTIONS_FORMAT,
        "model": model,
        "summary": table,
        "actors": records,
        "hparams": _jsonable(hparams or {}),
    }
    atomic_write_text(path, json.dumps(doc))
