"""Long-tail subsets from hand-written prediction files."""

from __future__ import annotations

import json

import pytest

from coirl.datamodules import DataError, build_longtail
from coirl.datamodules.longtail import FORMAT, l2_at, make_entry, read_predictions, write_predictions

PLAN = [[0.0, float(k)] for k in range(1, 7)]


def entry(l2, col=(0,) * 6, fut_valid=True) -> dict:
    return make_entry(PLAN, l2, col, fut_valid)


HARD = [0.4, 0.4, 0.7, 0.8, 2.0, 2.0]      # L2@1s 0.4, @2s 0.575 (not > 0.6), @3s 1.05
HARDER = [0.4, 0.4, 0.8, 0.9, 2.0, 2.0]    # @2s 0.625 -> in the subset
EASY = [0.1] * 6


@pytest.fixture()
def files(tmp_path):
    a = write_predictions(tmp_path / "law.json", "law", {
        "il": {"t1": entry(HARDER), "t2": entry(HARD), "t3": entry(EASY, col=(0, 0, 0, 0, 0, 1)),
               "t4": entry(HARDER, col=(1, 0, 0, 0, 0, 0), fut_valid=False), "t5": entry(EASY)},
        "rl": {"t5": entry(HARDER, col=(1,) * 6)},  # another actor: ignored for actor="il"
    })
    b = write_predictions(tmp_path / "coirl.json", "coirl", {
        "il": {"t1": entry(EASY), "t2": entry(EASY, col=(0, 1, 0, 0, 0, 0)), "t3": entry(EASY),
               "t4": entry(EASY), "t6": entry([5.0] * 6)},
    })
    return str(a), str(b)


def test_l2_at_is_stp3_average():
    assert l2_at(HARDER, 1) == pytest.approx(0.4)
    assert l2_at(HARDER, 2) == pytest.approx(0.625)
    assert l2_at(HARDER, 3) == pytest.approx(6.5 / 6)


def test_l2_and_collision_subsets_union_symmetric(files, tmp_path):
    a, b = files
    out = tmp_path / "lt" / "l2.txt"
    assert build_longtail([a, b], "l2", str(out)) == ["t1", "t6"]
    assert out.read_text() == "t1\nt6\n"
    assert build_longtail([b, a], "l2", str(tmp_path / "l2b.txt")) == ["t1", "t6"]
    assert build_longtail([a], "l2", str(tmp_path / "l2a.txt")) == ["t1"]
    assert build_longtail([a, b], "collision", str(tmp_path / "c.txt")) == ["t2", "t3"]
    assert build_longtail([b, a], "collision", str(tmp_path / "c2.txt")) == ["t2", "t3"]
    assert build_longtail([a], "collision", str(tmp_path / "c3.txt"), actor="rl") == ["t5"]


def test_bad_inputs_name_the_file_or_option(files, tmp_path):
    a, _ = files
    with pytest.raises(DataError, match="--kind must be 'l2' or 'collision'"):
        build_longtail([a], "col", str(tmp_path / "x.txt"))
    with pytest.raises(DataError, match=rf"{a}: no actor 'critic' \(actors: il, rl\)"):
        build_longtail([a], "l2", str(tmp_path / "x.txt"), actor="critic")
    bad = tmp_path / "bad.json"
    obj = json.loads(open(a).read())
    obj["actors"]["il"]["t1"]["l2"] = [0.1] * 5
    bad.write_text(json.dumps(obj))
    with pytest.raises(DataError, match=rf"{bad}: actors.il: token t1: 'l2' must have 6 values"):
        read_predictions(bad)
    bad.write_text(json.dumps({"format": "other"}))
    with pytest.raises(DataError, match=f"field 'format' must be '{FORMAT}'"):
        read_predictions(bad)
    with pytest.raises(DataError, match="prediction file .*missing.json not found"):
        read_predictions(tmp_path / "missing.json")
