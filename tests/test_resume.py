"""A run stopped mid-epoch and resumed from its checkpoint ends with exactly the weights of an
uninterrupted run: optimisers, schedulers, step counters, data position, RNG, reference critic
and competition state all come back."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from coirl.callbacks import Competition, EMACritic
from coirl.datamodules import NuScenesDataModule
from coirl.module import CoIRLModule
from tests.test_module import TINY


class StopAt(pl.Callback):
    """Simulates a stopped job: ends fit after ``step`` iterations (max_steps, hence the
    learning-rate schedule, stay those of the full run)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step >= self.step:
            trainer.should_stop = True


def _run(world: Path, out: Path, max_steps: int, ckpt_path: str | None = None,
         stop_at: int | None = None) -> tuple[CoIRLModule, Competition]:
    pl.seed_everything(0)
    model = CoIRLModule(**TINY, warmup_steps=2)
    dm = NuScenesDataModule(dataroot=str(world), image_size=(64, 36), batch_size=2)
    comp = Competition(every_n_steps=2, min_gap=-1.0, max_gap=1e9)  # fires every 2 steps, always merges
    ckpt = ModelCheckpoint(dirpath=str(out), every_n_train_steps=3, save_top_k=-1, filename="{step}")
    trainer = pl.Trainer(max_steps=max_steps, default_root_dir=str(out), accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                         enable_model_summary=False, limit_val_batches=0,
                         callbacks=[EMACritic(), comp, ckpt, *([StopAt(stop_at)] if stop_at else [])])
    trainer.fit(model, datamodule=dm, ckpt_path=ckpt_path)
    assert trainer.global_step == (stop_at or max_steps)
    return model, comp


def test_resume_mid_epoch_is_exact(tiny_world, tmp_path):
    full, comp_full = _run(tiny_world, tmp_path / "full", max_steps=6)
    part, _ = _run(tiny_world, tmp_path / "part", max_steps=6, stop_at=3)
    ckpt = tmp_path / "part" / "step=3.ckpt"
    assert ckpt.is_file()
    # the step-3 checkpoint holds the weights after the third optimiser step (Lightning's "AFTER
    # optimization", coirl.lightning_cli.QUIET_WARNINGS): with step 3's moments and counters, that resumes
    saved = torch.load(str(ckpt), map_location="cpu", weights_only=False)
    assert saved["global_step"] == 3
    for k, v in part.state_dict().items():
        assert torch.equal(saved["state_dict"][k], v), k
    resumed, comp_res = _run(tiny_world, tmp_path / "resumed", max_steps=6, ckpt_path=str(ckpt))
    full_sd, res_sd = full.state_dict(), resumed.state_dict()
    assert full_sd.keys() == res_sd.keys()
    for k in full_sd:
        assert torch.equal(full_sd[k], res_sd[k]), k
    assert comp_full.comparisons == comp_res.comparisons == 3
    assert comp_full.wins == comp_res.wins


class Killed(RuntimeError):
    """What :class:`KillAfterCheckpoint` raises (not a KeyboardInterrupt: Lightning would shut
    down gracefully; a kill has no teardown, and :func:`test_sigkilled_fit_resumes_exactly`
    sends a real SIGKILL)."""


class KillAfterCheckpoint(pl.Callback):
    """A job killed right after the checkpoint of iteration ``step`` was written and before the
    validation that follows it: raises when that validation starts."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_validation_start(self, trainer, pl_module) -> None:
        if trainer.global_step == self.step and trainer.state.fn == "fit":
            raise Killed(f"killed after the checkpoint of iteration {self.step}")


EPOCH = 4  # --trainer.limit_train_batches: epochs of 4 iterations, so 10 iterations span 3 epochs


def _demo_shaped(world: Path, out: Path, extra: tuple[str, ...] = (), kill_at: int | None = None):
    """The demo's config on the tiny world with its shape, and everything that draws randomness
    on: augmentation (photometric distortion and GridMask) in 2 loader workers, validation (with
    the train slice) every 2 iterations right after a checkpoint, the held-out competition every
    3 with ``measure_exchange``; epochs of :data:`EPOCH` iterations, 10 in all."""
    import yaml

    from coirl.cli import run
    from tests.conftest import cli_args

    callbacks = [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                  "init_args": {"dirpath": str(out / "ckpt"), "every_n_train_steps": 2, "save_top_k": -1,
                                "filename": "{step}", "save_last": False}}]
    if kill_at is not None:
        callbacks.append({"class_path": "tests.test_resume.KillAfterCheckpoint", "init_args": {"step": kill_at}})
    overlay = out / "shape.yaml"
    out.mkdir(parents=True, exist_ok=True)
    overlay.write_text(yaml.safe_dump({"trainer": {"callbacks": callbacks}}))
    return run(["fit", *cli_args(world, "configs/demo.yaml", extra=(
        "--config", str(overlay), "--trainer.fast_dev_run", "0", "--trainer.max_steps", "10",
        "--trainer.limit_train_batches", str(EPOCH), "--trainer.val_check_interval", "2",
        "--trainer.limit_val_batches", "1", "--trainer.limit_test_batches", "2",
        "--data.num_workers", "2", "--data.augment", "true", "--data.holdout_scenes", "1",
        "--data.train_slice_scenes", "1", "--competition.every_n_steps", "3",
        "--competition.measure_exchange", "true", "--trainer.logger", "false",
        "--trainer.default_root_dir", str(out), "--model.test_output", str(out / "test.json"),
        "--test_after_fit", "true", *extra))])


def _same_run(full, resumed, tmp_path: Path, dirs: tuple[str, str]) -> None:
    import json

    assert full.trainer.global_step == resumed.trainer.global_step == 10
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]
    comp = [next(c for c in r.trainer.callbacks if isinstance(c, Competition)) for r in (full, resumed)]
    assert comp[0].history == comp[1].history and len(comp[0].history) == 3
    tables = [json.loads((tmp_path / d / "test.json").read_text())["summary"] for d in dirs]
    assert tables[0] == tables[1]


def test_demo_shaped_run_killed_mid_epoch_resumes_exactly_across_epochs(tiny_world, tmp_path):
    """Killed after the checkpoint of iteration 6 (mid-epoch: epochs end at 4 and 8) and resumed,
    the run crosses the next epoch boundary (a new permutation, new augmentation draws) and ends
    with the uninterrupted run's weights, competition history and test table."""
    full = _demo_shaped(tiny_world, tmp_path / "full")
    with pytest.raises(Killed):
        _demo_shaped(tiny_world, tmp_path / "killed", kill_at=6)
    ckpt = tmp_path / "killed" / "ckpt" / "step=6.ckpt"
    assert ckpt.is_file() and not (tmp_path / "killed" / "ckpt" / "step=8.ckpt").exists()
    saved = torch.load(str(ckpt), map_location="cpu", weights_only=False)
    assert saved["global_step"] == 6 and saved["epoch"] == 6 // EPOCH  # mid-epoch 1
    resumed = _demo_shaped(tiny_world, tmp_path / "resumed", extra=("--ckpt_path", str(ckpt)))
    _same_run(full, resumed, tmp_path, ("full", "resumed"))


def _fit_process(world: Path, out: Path, *extra: str) -> "subprocess.Popen":
    """``coirl fit`` of the demo config on the tiny world in its own process: epochs of 3
    iterations, 9 in all, augmentation on, a checkpoint (``last.ckpt``) every iteration."""
    import subprocess
    import sys

    from tests.conftest import cli_args

    args = cli_args(world, "configs/demo.yaml", extra=(
        "--trainer.fast_dev_run", "0", "--trainer.max_steps", "9", "--trainer.limit_train_batches", "3",
        "--trainer.limit_val_batches", "0", "--data.augment", "true", "--data.holdout_scenes", "1",
        "--competition.every_n_steps", "2", "--trainer.logger", "false", "--num_threads", "1",
        "--trainer.default_root_dir", str(out), "--model.test_output", str(out / "test.json"),
        "--trainer.limit_test_batches", "2", "--test_after_fit", "true", *extra))
    overlay = out / "ckpt.yaml"
    out.mkdir(parents=True, exist_ok=True)
    overlay.write_text("trainer:\n  callbacks:\n    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
                       f"      init_args: {{dirpath: {out / 'ckpt'}, every_n_train_steps: 1, save_last: true, save_top_k: 0}}\n")
    return subprocess.Popen([sys.executable, "-c", "import sys; from coirl.cli import main; sys.argv[0] = 'coirl'; main()",
                             "fit", *args, "--config", str(overlay)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_sigkilled_fit_resumes_exactly(tiny_world, tmp_path):
    """``coirl fit`` SIGKILLed (no teardown, maybe in the middle of writing a checkpoint) as soon
    as its first ``last.ckpt`` exists, then resumed with ``--ckpt_path .../last.ckpt``, ends with
    the uninterrupted run's final weights and test table; the resume crosses an epoch boundary."""
    import json
    import signal
    import time

    full = _fit_process(tiny_world, tmp_path / "full")
    out, _ = full.communicate(timeout=600)
    assert full.returncode == 0, out[-3000:]
    killed = _fit_process(tiny_world, tmp_path / "killed")
    last = tmp_path / "killed" / "ckpt" / "last.ckpt"
    deadline = time.monotonic() + 600
    while not last.exists() and killed.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    killed.send_signal(signal.SIGKILL)
    out, _ = killed.communicate(timeout=60)
    assert killed.returncode == -signal.SIGKILL, out[-3000:]
    step = torch.load(str(last), map_location="cpu", weights_only=False)["global_step"]  # a whole file (atomic)
    assert 1 <= step < 6, step  # at least one epoch boundary (3, 6) lies ahead
    resumed = _fit_process(tiny_world, tmp_path / "resumed", "--ckpt_path", str(last))
    out, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, out[-3000:]
    a = torch.load(str(tmp_path / "full" / "ckpt" / "last.ckpt"), map_location="cpu", weights_only=False)
    b = torch.load(str(tmp_path / "resumed" / "ckpt" / "last.ckpt"), map_location="cpu", weights_only=False)
    assert a["global_step"] == b["global_step"] == 9
    assert a["state_dict"].keys() == b["state_dict"].keys()
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    tables = [json.loads((tmp_path / d / "test.json").read_text())["summary"] for d in ("full", "resumed")]
    assert tables[0] == tables[1]
