"""What the demo prints (issue 14): the results table intact, no Lightning metric box, no
library warnings with code examples, no Lightning advertisements."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
import warnings

import pytest
import torch

from coirl.lightning_cli import QUIET_LOG_PREFIXES, QUIET_WARNINGS, quiet_libraries
from coirl.cli import run as main
from coirl.callbacks.test_report import COLUMNS
from tests.conftest import REPO, cli_args


# Warnings a demo-shaped run may print, each (regex on the message, why it is fine). Any other
# warning fails test_demo_shaped_run_prints_no_warning_and_no_code: silence it in
# coirl.lightning_cli.QUIET_WARNINGS with its reason, fix its cause, or list it here with a reason.
ALLOWED_WARNINGS: tuple[tuple[str, str], ...] = ()

# Runs `coirl ARGS` as the console does, recording what the user would see as a warning: every
# warning that passes the filters (warnings.showwarning) and every log record at WARNING or above.
PROBE = """
import json, logging, sys, warnings
record = open(sys.argv[1], "w")
def note(kind, text, where):
    record.write(json.dumps({"kind": kind, "message": text, "where": where}) + "\\n"); record.flush()
show = warnings.showwarning
def showwarning(message, category, filename, lineno, file=None, line=None):
    note(category.__name__, str(message), f"{filename}:{lineno}")
    show(message, category, filename, lineno, file, line)
warnings.showwarning = showwarning
handle = logging.Logger.handle
def handle_record(self, rec):
    if rec.levelno >= logging.WARNING:
        note(rec.levelname, rec.getMessage(), f"{rec.pathname}:{rec.lineno}")
    return handle(self, rec)
logging.Logger.handle = handle_record
from coirl.cli import main
main(sys.argv[2:])
"""
# A Python warning as printed: "path/file.py:123: [Category: ]message".
WARNING_LINE = re.compile(r"^\S+\.py:\d+: ")


def code_example_lines(text: str) -> list[str]:
    """The lines of ``text`` that look like a code example: a ``def`` at the start of a line or
    indented 4 spaces, or a line ending in ``:`` followed by an indented line."""
    lines = re.split(r"\r\n|\r|\n", text)
    found = [line for line in lines if line.startswith(("def ", "    def "))]
    found += [a for a, b in zip(lines, lines[1:]) if a.rstrip().endswith(":") and b.startswith(("    ", "\t"))
              and b.strip()]
    return found


def _allowed(message: str) -> bool:
    return any(re.search(regex, message) for regex, _ in ALLOWED_WARNINGS)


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
        warnings.warn("Using ModelCheckpoint with manual optimization and every_n_train_steps, but no "
                      "pre-optimization state was saved. ... Example:\ndef training_step(...)", UserWarning)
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


def test_code_example_lines_finds_the_block_lightning_printed():
    """The detector flags the block Lightning 2.6.6's ModelCheckpoint printed (its first lines) and
    nothing in a clean run's lines."""
    block = ("model_checkpoint.py:401: Using ModelCheckpoint with manual optimization ... Example:\n"
             "def training_step(self, batch, batch_idx):\n"
             "    # ... forward pass, loss calculation, backward pass ...\n"
             "    if not hasattr(self, 'saved_models'):\n"
             "        self.saved_models = {}\n")
    assert code_example_lines(block) == ["def training_step(self, batch, batch_idx):",
                                         "def training_step(self, batch, batch_idx):",
                                         "    if not hasattr(self, 'saved_models'):"]
    assert code_example_lines("Epoch 0:  50%|##   | 2/4 [00:01<00:01]\rEpoch 0: 100%|\nSeed set to 0\n"
                              "planner    L2_1s\n  | Name | Type\n") == []
    assert WARNING_LINE.match(block) and not WARNING_LINE.match("Seed set to 0")


def test_demo_shaped_run_prints_no_warning_and_no_code(tiny_world, tmp_path):
    """A demo-shaped fit as the console runs it (a subprocess: no pytest warning filters), with
    validation, checkpoints every 2 steps (manual optimisation) and the test after fit: no code
    example anywhere in stdout + stderr, and no warning that :data:`ALLOWED_WARNINGS` does not list."""
    overlay = tmp_path / "checkpoints_every_2.yaml"  # the demo's callbacks, saving every 2 steps instead of 200
    overlay.write_text(
        "trainer:\n  callbacks:\n"
        "    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
        "      init_args: {save_last: true, save_top_k: -1, every_n_train_steps: 2}\n"
        "    - class_path: lightning.pytorch.callbacks.LearningRateMonitor\n"
        "      init_args: {logging_interval: step}\n")
    record = tmp_path / "warnings.jsonl"
    args = cli_args(tiny_world, "configs/demo.yaml", extra=(
        "--config", str(overlay), "--trainer.fast_dev_run", "0", "--trainer.max_steps", "4",
        "--trainer.val_check_interval", "2", "--trainer.limit_val_batches", "2",
        "--trainer.log_every_n_steps", "2",  # the tiny world's epoch (5 batches) is shorter than the demo's 10
        "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"), "--num_threads", "1"))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("PYTHONWARNINGS", None)
    proc = subprocess.run([sys.executable, "-c", PROBE, str(record), "fit", *args], capture_output=True, text=True,
                          cwd=tmp_path, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run_dir = tmp_path / "runs" / "demo" / "version_0"
    saved = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert saved == ["epoch=0-step=2.ckpt", "epoch=0-step=4.ckpt", "last.ckpt"]  # every 2 steps
    assert (run_dir / "test_results.json").is_file()  # test_after_fit ran
    output = proc.stdout + proc.stderr
    assert "IL actor (deployed)" in output
    assert code_example_lines(output) == []
    seen = [json.loads(line) for line in record.read_text().splitlines()]
    assert [w for w in seen if not _allowed(w["message"])] == []
    for w in seen:
        assert code_example_lines(w["message"]) == [], w
    printed = [line for line in re.split(r"\r\n|\r|\n", output) if WARNING_LINE.match(line)]
    assert [line for line in printed if not _allowed(line)] == []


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
