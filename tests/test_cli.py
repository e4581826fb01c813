"""The coirl command: config bases, one-line errors, checkpoint -> `coirl test` round trip."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from coirl.config import UserError, config_bases, expand_configs
from coirl.cli import run as main
from tests.conftest import REPO, cli_args


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("COIRL_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "coirl.cli", *args], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=300)


def run_in_process(*args: str) -> subprocess.CompletedProcess:
    """``coirl ARGS`` in this process (no ~9 s interpreter and torch start-up): exit status and
    what it printed. One subprocess test (unknown config key) keeps the real console path."""
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    code = 0
    env = os.environ.pop("COIRL_DEBUG", None)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main(list(args))
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        if env is not None:
            os.environ["COIRL_DEBUG"] = env
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def test_config_bases_chain(tmp_path):
    (tmp_path / "a.yaml").write_text("model:\n  beta: 1.0\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.yaml").write_text("# base: ../a.yaml\n# comment\nmodel:\n  beta: 2.0\n")
    (tmp_path / "c.yaml").write_text("# base: sub/b.yaml\nmodel: {}\n")
    chain = config_bases(str(tmp_path / "c.yaml"))
    assert [Path(c).resolve() for c in chain] == [(tmp_path / n).resolve() for n in ("a.yaml", "sub/b.yaml", "c.yaml")]
    assert expand_configs(["fit", "--config", str(tmp_path / "sub" / "b.yaml"), "--x", "1"])[1:5:2] == [
        "--config", "--config"]
    (tmp_path / "loop.yaml").write_text("# base: loop.yaml\n")
    with pytest.raises(UserError, match="loops"):
        config_bases(str(tmp_path / "loop.yaml"))


def test_ablation_overlay_changes_only_its_keys():
    chain = config_bases(str(REPO / "configs/ablations/beta_0.yaml"))
    assert [Path(c).name for c in chain] == ["trainer.yaml", "model_paper.yaml", "data_paper.yaml", "coirl.yaml", "beta_0.yaml"]


def _one_error_line(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr[-2000:]
    assert lines[0].startswith("coirl: error:")
    for n in needles:
        assert n in lines[0], lines[0]


def test_unknown_config_key_is_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  no_such_option: 3\n")
    _one_error_line(run_cli("fit", "--config", str(REPO / "configs/demo.yaml"), "--config", str(bad)), "no_such_option")


def test_missing_checkpoint_is_one_line(tmp_path):
    _one_error_line(run_in_process("test", "--config", str(REPO / "configs/demo.yaml"), "--ckpt_path",
                                   str(tmp_path / "nope.ckpt")),
                    "nope.ckpt")


def test_empty_dataroot_is_one_line(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    _one_error_line(run_in_process("fit", "--config", str(REPO / "configs/demo.yaml"), "--data.dataroot",
                                   str(empty), "--data.synthesize", "false"), str(empty))


def test_print_config(tmp_path):
    proc = run_in_process("fit", "--config", str(REPO / "configs/coirl.yaml"), "--print_config")
    assert proc.returncode == 0, proc.stderr[-2000:]
    cfg = yaml.safe_load(proc.stdout)
    assert cfg["model"]["beta"] == 0.005 and cfg["competition"]["mode"] == "exchange"
    # the masks are set by the causal_mask group only (linked to model.il_mask / rl_mask)
    assert cfg["causal_mask"] == {"il": "inverse", "rl": "inverse"} and "il_mask" not in cfg["model"]


def test_checkpoint_then_test_round_trip(tiny_world, tmp_path, capsys, monkeypatch):
    """fit with a relative dataroot, then ``coirl test --config`` of the run's saved config.yaml
    from another folder: the saved config names the world absolutely, so the test reads the same
    world (no new world synthesised into the current folder) and the checkpoint's weights."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    fit = main(["fit", *cli_args(Path(os.path.relpath(tiny_world)), "configs/demo.yaml", extra=(
        "--trainer.fast_dev_run", "0", "--trainer.max_steps", "3", "--trainer.limit_val_batches", "1",
        "--trainer.val_check_interval", "3", "--trainer.default_root_dir", str(tmp_path), "--test_after_fit", "false",
        "--trainer.logger.init_args.save_dir", str(tmp_path / "runs")))])
    ckpt = Path(fit.trainer.checkpoint_callback.last_model_path)
    assert ckpt.is_file() and fit.trainer.global_step == 3
    saved = yaml.safe_load((ckpt.parent.parent / "config.yaml").read_text())
    assert saved["data"]["dataroot"] == str(tiny_world.resolve())
    weights = {k: v.clone() for k, v in fit.model.state_dict().items()}
    out_json = tmp_path / "test.json"
    monkeypatch.chdir(tmp_path / "b")
    test = main(["test", "--config", str(ckpt.parent.parent / "config.yaml"), "--trainer.fast_dev_run", "0",
                 "--ckpt_path", str(ckpt), "--model.test_output", str(out_json), "--trainer.logger", "false",
                 "--trainer.default_root_dir", str(tmp_path / "test")])
    assert Path(test.datamodule.dataroot).resolve() == tiny_world.resolve() and not any((tmp_path / "b").iterdir())
    for k, v in test.model.state_dict().items():
        assert torch.equal(v, weights[k]), k
    printed = capsys.readouterr().out
    assert "IL actor" in printed and "RL actor" in printed and "baseline: constant velocity" in printed
    doc = json.loads(out_json.read_text())
    assert doc["format"] == "coirl-predictions/1"
    assert set(doc["summary"]) == {"il", "rl", "const_vel", "mean_cmd"}
    n_test = len(test.datamodule.test_dataset())
    assert len(doc["actors"]["il"]) == n_test
    rec = next(iter(doc["actors"]["il"].values()))
    assert len(rec["plan"]) == 6 and len(rec["l2"]) == 6 and len(rec["col"]) == 6


def test_data_longtail_command(tmp_path, capsys):
    from coirl.datamodules.longtail import make_entry, write_predictions

    far = make_entry([[0, 1]] * 6, [0.5, 0.7, 0.9, 1.1, 1.3, 1.5], [0] * 6, True)  # L2@1/2/3s 0.6/0.8/1.0 -> not > 1.0
    farther = make_entry([[0, 1]] * 6, [0.5, 0.7, 0.9, 1.1, 1.3, 1.7], [0] * 6, True)  # @3s 1.033 > 1.0
    hit = make_entry([[0, 1]] * 6, [0.0] * 6, [0, 0, 0, 0, 0, 1], True)
    write_predictions(tmp_path / "a.json", "law", {"il": {"t1": far, "t2": hit}})
    write_predictions(tmp_path / "b.json", "coirl", {"il": {"t1": farther, "t2": make_entry([[0, 1]] * 6, [0.0] * 6, [0] * 6, True)}})
    for kind, expected in (("l2", ["t1"]), ("collision", ["t2"])):
        out = tmp_path / f"{kind}.txt"
        main(["data", "longtail", "--pred", str(tmp_path / "a.json"), "--pred", str(tmp_path / "b.json"),
              "--kind", kind, "--out", str(out)])
        assert out.read_text().split() == expected
    assert "1 tokens written" in capsys.readouterr().out


def test_a_base_already_read_is_not_read_again():
    """--config ROW --config PRESET applies the preset's own keys on top of the row: the preset's
    base (coirl.yaml, already in the row's chain) does not undo the row."""
    from tests.conftest import composed_config

    cfg = composed_config("configs/ablations/coirl_wo_wm.yaml", "configs/coirl_release.yaml")["model"]
    assert (cfg["rl_method"], cfg["pggs_form"], cfg["pg_estimator"], cfg["optimizer"]) == ("pggs", "release", "release",
                                                                                          "single")
    chain = expand_configs(["fit", "--config", str(REPO / "configs/ablations/coirl_wo_wm.yaml"),
                            "--config", str(REPO / "configs/coirl_release.yaml")])
    files = [Path(c).resolve() for c in chain[2::2]]
    assert len(files) == len(set(files)) == 6 and files[-1].name == "coirl_release.yaml"


def test_help_lists_every_subcommand_with_one_line(capsys):
    from coirl.cli import SUBCOMMANDS

    main(["--help"])
    out = capsys.readouterr().out.splitlines()
    rows = [ln.split()[0] for ln in out if ln.startswith("  ")]
    assert rows == list(SUBCOMMANDS) == ["fit", "validate", "test", "predict", "data", "sim", "export", "experiments"]
    assert all(len(ln.split()) > 2 for ln in out if ln.startswith("  "))  # each with its line of help
    with pytest.raises(SystemExit) as e:
        main(["train"])
    assert e.value.code == 2 and "unknown subcommand 'train'" in capsys.readouterr().err
