"""A fixed-seed training step, summarised: the logged losses and exact sums of every parameter.

A refactor must leave the training path as it was: ``tests/test_configs.py`` runs one step of
every config on the tiny world and compares :func:`fingerprint` with
``tests/reference/one_step.json`` (within :data:`TOLERANCE` on any machine, to the bit with
``COIRL_EXACT_REFERENCE=1`` on the machine that wrote it), written by::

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
# A reference written on another CPU is compared within a stated tolerance, a bit-exact one only
# where it belongs (the same machine, before and after a refactor: COIRL_EXACT_REFERENCE=1).
# - Losses (logged before the update): relative 1e-4. Drift across CPU classes measured: 1.0e-5
#   (issue 29: train/loss 3.2723708 on a 2-core AMD EPYC against 3.2724040 written on an Intel
#   Xeon with AVX-512); 0 on this project's AMD EPYC (AVX-512) with ATEN_CPU_CAPABILITY avx2 or
#   default and MKL/oneDNN capped at SSE4 (every loss bit-identical to the Intel file). A changed
#   equation moves a loss far more (the sign of the actor's loss, tests/test_mutations.py, flips it).
# - The RL actor's loss (train/loss_act): relative 1e-2 (LOSS_TOLERANCE). It is -mean(A * log p) with
#   group z-scored advantages, whose terms sum to about zero, so it is a small difference of large
#   terms and carries their float drift multiplied by mean |A log p| / |mean A log p|. Measured on a
#   2-core AMD EPYC with AVX2 but no AVX-512 (2026-12-22, torch 2.14.1): demo.yaml 0.0444775 against
#   the file's 0.0444653 (2.7e-4), coirl.yaml 0.3268865 against 0.3269217 (1.1e-4), and 0.044431 to
#   0.044501 (up to 8.1e-4) under ATEN_CPU_CAPABILITY=default, MKL_CBWR=COMPATIBLE or
#   ONEDNN_MAX_CPU_ISA=SSE41, while every other loss stayed within 1e-4. The actor's gradient is
#   still checked to a sign flip by the parameter sums below.
# - Parameter sums after the step (sum, sum of squares, sum of |x|; the count exactly): within
#   FLIP_TOLERANCE x 4 lr absolute (lr: the config's model.lr), plus 1e-7 relative for rounding.
#   Adam's first step moves each weight by lr x sign(gradient) (bias-corrected m / sqrt(v) = +-1),
#   so float drift shows only where a gradient is within drift of 0 and flips sign: a flip moves
#   the sum and the sum of |x| by 2 lr, the sum of squares by 4 lr |x|. Measured drift: 5e-9
#   relative (law.yaml; the settings above), no flip. A one-line change to a loss's gradient alone
#   (L_wm reading s_{T-3} detached: every logged loss unchanged) moved law.yaml's sum by 0.0104,
#   5x the tolerance there (2e-3 at lr 5e-5).
EXACT = os.environ.get("COIRL_EXACT_REFERENCE", "") not in ("", "0")
TOLERANCE = {"losses": 0.0 if EXACT else 1e-4, "params": 0.0 if EXACT else 1e-7}
FLIP_TOLERANCE = 0 if EXACT else 10  # sign flips of Adam's first step allowed across machines
LOSS_TOLERANCE = {} if EXACT else {"train/loss_act": 1e-2}  # per-loss overrides of TOLERANCE["losses"]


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


def compare(got: dict, want: dict, lr: float = 0.0) -> list[str]:
    """Differences of two fingerprints beyond :data:`TOLERANCE` (:data:`LOSS_TOLERANCE` for the
    losses it names; for parameter sums, :data:`FLIP_TOLERANCE` sign flips of a first Adam step of
    learning rate ``lr``); empty when they agree."""
    out = []
    if set(got["losses"]) != set(want["losses"]):
        out.append(f"loss keys {sorted(got['losses'])} != {sorted(want['losses'])}")
    for group in ("losses", "params"):
        for k, w in want[group].items():
            rtol = LOSS_TOLERANCE.get(k, TOLERANCE[group]) if group == "losses" else TOLERANCE[group]
            atol = FLIP_TOLERANCE * 4 * lr if group == "params" else rtol * 1e-3
            g = got[group].get(k)
            exact = rtol == 0 or k == "count"
            if g is None or not (g == w if exact else math.isclose(g, w, rel_tol=rtol, abs_tol=atol)):
                out.append(f"{group}.{k}: {g!r} != reference {w!r} (relative tolerance {rtol:g}, absolute {atol:g})")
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
