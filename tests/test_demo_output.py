"""What the demo prints (issue 14): the results table intact, no Lightning metric box, no
library warnings with code examples, no Lightning advertisements."""

from __future__ import annotations

import logging
import re
import warnings

import pytest
import torch

from coirl.lightning_cli import QUIET_LOG_PREFIXES, QUIET_WARNINGS, quiet_libraries
from coirl.cli import run as main
from coirl.callbacks.test_report import COLUMNS
from tests.conftest import REPO, cli_args


def _quiet(message: str) -> bool:
    return any(re.search(regex, message) for regex, _, _ in QUIET_WARNINGS)


def test_quiet_filters_drop_only_the_listed_messages():
    quiet_libraries()
    log = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    with warnings.catch_warnings(record=True) as seen:
        # catch_warnings keeps the filters installed above; "always" goes last, after them
        warnings.filterwarnings("always", message="other")
        warnings.warn("'set_vital' is deprecated, please do not call", UserWarning)
        warnings.warn("`isinstance(treespec, LeafSpec)` is deprecated, use ...", FutureWarning)
        warnings.warn("other message", UserWarning)
    assert [str(w.message) for w in seen] == ["other message"]
    keep = logging.LogRecord(log.name, logging.INFO, __file__, 1, "Seed set to 0", None, None)
    tip = logging.LogRecord(log.name, logging.INFO, __file__, 1, QUIET_LOG_PREFIXES[0] + " install x", None, None)
    assert [log.filter(r) for r in (keep, tip)] == [True, False]


def test_fit_then_test_prints_only_our_table(tiny_world, tmp_path, capsys, caplog, recwarn, monkeypatch):
    caplog.set_level(logging.INFO)
    set_threads: list[int] = []
    monkeypatch.setattr(torch, "set_num_threads", set_threads.append)  # record only: later tests keep theirs
    main(["fit", *cli_args(tiny_world, "configs/demo.yaml", extra=(
        "--trainer.default_root_dir", str(tmp_path), "--test_after_fit", "true", "--num_threads", "1",
        "--model.test_output", str(tmp_path / "test.json")))])
    assert set_threads == [1]
    out = capsys.readouterr()
    lines = (out.out + out.err).split("\n")  # not splitlines: a bar's \r on the header line counts as broken
    header = [line for line in lines if "L2_avg" in line and "planner" in line]
    assert len(header) == 1 and header[0].split() == ["planner", *COLUMNS] and header[0].startswith("planner")
    assert any(line.startswith("IL actor (deployed)") for line in lines)
    assert not any("Test metric" in line or line.startswith("\u2500" * 10) for line in lines)  # Lightning's box
    assert not [str(w.message) for w in recwarn if _quiet(str(w.message))]
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("GPU available") for m in messages)  # Lightning's info lines are still shown
    assert not any(m.startswith(QUIET_LOG_PREFIXES) for m in messages)


def test_num_threads_below_one_is_a_user_error(tiny_world, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["fit", *cli_args(tiny_world, "configs/demo.yaml", extra=("--num_threads", "0"))])
    assert exit_.value.code == 2
    assert "coirl: error: --num_threads must be >= 1 or null, got 0" in capsys.readouterr().err


def test_coirl_test_prints_no_lightning_box_by_default(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["test", "--config", str(REPO / "configs/demo.yaml"), "--print_config"])
    assert exit_.value.code == 0
    lines = capsys.readouterr().out.splitlines()
    assert "verbose: false" in lines and "test_after_fit: true" in lines
