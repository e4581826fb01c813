"""A fixed-seed training step, summarised: the logged losses and exact sums of every parameter.

The redesign of issue 22 (and any refactor after it) must leave the training path bit for bit
as it was. ``tests/test_configs.py`` runs one step of every config on the tiny world and compares
:func:`fingerprint` with ``tests/reference/one_step.json``, written before the move by::

    python3 -m tests.step_fingerprint --write

Parameter sums are ``math.fsum`` over the float64 values (exact, so independent of the order
and the names of the parameters: a module may be moved or renamed without changing them).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path


REFERENCE = Path(__file__).resolve().parent / "reference" / "one_step.json"
# Loss values and parameter sums agree bit for bit on the machine that wrote the file; another
# CPU (other BLAS kernels) may differ in the last bits of float32. COIRL_EXACT_REFERENCE=1
# demands equality to the bit (a refactor checked on the machine that wrote the reference).
RTOL = 0.0 if os.environ.get("COIRL_EXACT_REFERENCE", "") not in ("", "0") else 1e-5


def fingerprint(cli) -> dict:
    """``{"losses": {train/loss*: value}, "params": {count, sum, sumsq, abs}}`` after the step."""
    losses = {k: float(v) for k, v in sorted(cli.trainer.callback_metrics.items()) if k.startswith("train/loss")}
    values = [p.detach().double().flatten().tolist() for p in cli.model.parameters()]
    flat = [x for v in values for x in v]
    return {
        "losses": losses,
        "params": {"count": len(flat), "sum": math.fsum(flat), "sumsq": math.fsum(x * x for x in flat),
                   "abs": math.fsum(abs(x) for x in flat)},
    }


def load_reference() -> dict:
    return json.loads(REFERENCE.read_text()) if REFERENCE.is_file() else {}


def compare(got: dict, want: dict) -> list[str]:
    """Differences of two fingerprints beyond :data:`RTOL` (empty when they agree)."""
    out = []
    if set(got["losses"]) != set(want["losses"]):
        out.append(f"loss keys {sorted(got['losses'])} != {sorted(want['losses'])}")
    for group in ("losses", "params"):
        for k, w in want[group].items():
            g = got[group].get(k)
            if g is None or not (g == w if RTOL == 0 else math.isclose(g, w, rel_tol=RTOL, abs_tol=RTOL * 1e-3)):
                out.append(f"{group}.{k}: {g!r} != reference {w!r}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="(re)write tests/reference/one_step.json")
    ap.add_argument("-k", default="", help="only the configs whose test id matches (pytest -k)")
    args = ap.parse_args()
    import tempfile

    import pytest

    os.environ["COIRL_WRITE_REFERENCE"] = str(REFERENCE) if args.write else ""
    tmp = tempfile.mkdtemp()
    raise SystemExit(pytest.main(["-q", "-p", "no:randomly", "tests/test_configs.py", "-k", f"one_step and ({args.k})" if args.k else "one_step",
                                  "--basetemp", tmp, "-o", "addopts="]))


if __name__ == "__main__":
    main()
