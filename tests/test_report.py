"""The printed results table: rows, columns, and the verdicts against both baselines."""

from coirl.callbacks.test_report import COLUMNS, format_table


def _row(l2: float) -> dict:
    return {**{c: 0.0 for c in COLUMNS}, "L2_avg": l2, "count": 272}


def test_table_rows_and_baseline_verdicts():
    table = {"il": _row(3.27), "rl": _row(4.5), "const_vel": _row(2.30), "mean_cmd": _row(3.72)}
    text = format_table(table, deploy="il").splitlines()
    assert text[0].split() == ["planner", *COLUMNS]
    labels = [line[:40].strip() for line in text[2:6]]
    assert labels == ["IL actor (deployed)", "RL actor", "baseline: constant velocity",
                      "baseline: mean trajectory per command"]
    assert float(text[2].split()[6]) == 3.27  # L2_avg column of the IL actor
    assert "IL actor beats the mean trajectory per command on L2 avg (3.270 vs 3.720 m)" in text
    assert "RL actor does not beat the mean trajectory per command on L2 avg (4.500 vs 3.720 m)" in text
    assert "IL actor does not beat constant velocity on L2 avg (3.270 vs 2.300 m)" in text
    assert text[-1] == "samples (fut_valid): 272"
