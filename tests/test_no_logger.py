"""Runs without a logger (``--trainer.logger false``, issue 25): fit drops the callbacks that only
log, and no run writes into the current folder; outputs go to ``--trainer.default_root_dir``, to
the checkpoint's run folder, or (fast_dev_run) to a temporary folder, each said in one note."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint

from coirl.cli import run as main
from tests.conftest import REPO, cli_args

OLD_DEMO_CKPT = REPO / "tests" / "reference" / "ckpt_demo_6daf8cc.ckpt"  # a demo checkpoint (tests/test_checkpoints.py)


@pytest.fixture
def cwd(tmp_path, monkeypatch) -> Path:
    """An empty current folder: each test asserts that it stays empty."""
    folder = tmp_path / "cwd"
    folder.mkdir()
    monkeypatch.chdir(folder)
    return folder


def _notes(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.getMessage().startswith(("no logger:", "fast_dev_run:"))]


def test_fit_without_logger_drops_the_lr_monitor_and_writes_to_default_root_dir(tiny_world, tmp_path, cwd, caplog):
    caplog.set_level(logging.INFO)
    root = tmp_path / "out"
    cli = main(["fit", *cli_args(tiny_world, "configs/demo.yaml", extra=(
        "--trainer.logger", "false", "--trainer.fast_dev_run", "0", "--trainer.max_steps", "2",
        "--trainer.limit_val_batches", "0", "--trainer.default_root_dir", str(root), "--test_after_fit", "true"))])
    assert cli.trainer.global_step == 2 and cli.trainer.loggers == []
    kinds = [type(c) for c in cli.trainer.callbacks]
    assert LearningRateMonitor not in kinds and ModelCheckpoint in kinds
    assert _notes(caplog) == ["no logger: LearningRateMonitor dropped (it only logs; --trainer.logger to keep it)"]
    assert list(cwd.iterdir()) == []
    assert sorted(p.name for p in root.iterdir()) == [
        "checkpoints", "competition.json", "config.yaml", "diagnostics.json", "test_results.json"]
    assert (root / "checkpoints" / "last.ckpt").is_file()
    assert "LearningRateMonitor" not in (root / "config.yaml").read_text()  # the config that ran


def test_fast_dev_run_without_logger_runs_and_keeps_nothing_in_the_current_folder(tiny_world, cwd, caplog):
    """The issue's command, ``coirl fit --config configs/demo.yaml --trainer.logger false
    --trainer.fast_dev_run 1`` (on the tiny world), ended in LearningRateMonitor's traceback."""
    caplog.set_level(logging.INFO)
    cli = main(["fit", *cli_args(tiny_world, "configs/demo.yaml", extra=("--trainer.logger", "false"))])
    try:
        assert cli.trainer.fast_dev_run and cli.trainer.global_step == 1
        assert list(cwd.iterdir()) == []
        temp = Path(cli.trainer.default_root_dir)
        assert temp.name.startswith("coirl-fast_dev_run-") and temp.parent != cwd
        assert _notes(caplog) == [
            "no logger: LearningRateMonitor dropped (it only logs; --trainer.logger to keep it)",
            f"fast_dev_run: outputs go to the temporary folder {temp} (--trainer.default_root_dir to keep them)"]
        assert json.loads((temp / "test_results.json").read_text())["model"] == "decoupled"  # test_after_fit's (the demo's strategy)
    finally:
        shutil.rmtree(cli.trainer.default_root_dir)


def test_test_without_logger_writes_beside_the_checkpoint(tiny_world, tmp_path, cwd, caplog):
    caplog.set_level(logging.INFO)
    run_dir = tmp_path / "runs" / "demo" / "version_0"
    (run_dir / "checkpoints").mkdir(parents=True)
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    shutil.copy(OLD_DEMO_CKPT, ckpt)
    (run_dir / "config.yaml").write_text("the fit's config\n")
    main(["test", *cli_args(tiny_world, "configs/demo.yaml", extra=(
        "--trainer.logger", "false", "--trainer.fast_dev_run", "0", "--trainer.limit_test_batches", "2",
        "--ckpt_path", str(ckpt)))])
    assert list(cwd.iterdir()) == []
    assert _notes(caplog) == [f"no logger: outputs go to {run_dir}, the checkpoint's run folder "
                              "(--trainer.default_root_dir to choose)"]
    assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoints", "config.yaml", "test_config.yaml",
                                                         "test_results.json"]
    assert (run_dir / "config.yaml").read_text() == "the fit's config\n"  # not overwritten by the test's
    assert "ckpt_path:" in (run_dir / "test_config.yaml").read_text()
    doc = json.loads((run_dir / "test_results.json").read_text())
    assert set(doc["summary"]) == {"il", "rl", "const_vel", "mean_cmd"}
    assert [p.name for p in (run_dir / "checkpoints").iterdir()] == ["last.ckpt"]


def test_without_logger_folder_or_run_checkpoint_is_one_error_naming_the_option(tiny_world, tmp_path, cwd, capsys):
    loose = tmp_path / "loose.ckpt"  # not in a run's checkpoints/ folder: nowhere to write beside it
    shutil.copy(OLD_DEMO_CKPT, loose)
    for sub, extra in (("fit", ()), ("test", ("--ckpt_path", str(loose)))):
        with pytest.raises(SystemExit) as exit_:
            main([sub, *cli_args(tiny_world, "configs/demo.yaml", extra=(
                "--trainer.logger", "false", "--trainer.fast_dev_run", "0", *extra))])
        assert exit_.value.code == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and err[0].startswith(f"coirl: error: coirl {sub} without a logger (--trainer.logger false)")
        assert "--trainer.default_root_dir" in err[0]
    assert list(cwd.iterdir()) == []
