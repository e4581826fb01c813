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


class KillAfterCheckpoint(pl.Callback):
    """A job killed right after the checkpoint of iteration ``step`` was written and before the
    validation that follows it: raises when that validation starts."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_validation_start(self, trainer, pl_module) -> None:
        if trainer.global_step == self.step and trainer.state.fn == "fit":
            raise KeyboardInterrupt(f"killed after the checkpoint of iteration {self.step}")


def _demo_shaped(world: Path, out: Path, extra: tuple[str, ...] = (), kill_at: int | None = None):
    """The demo's config on the tiny world with its shape: validation (with the train slice) every
    4 iterations right after a checkpoint, 2 loader workers, the held-out competition every 3."""
    import yaml

    from coirl.cli import run
    from tests.conftest import cli_args

    callbacks = [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                  "init_args": {"dirpath": str(out / "ckpt"), "every_n_train_steps": 4, "save_top_k": -1,
                                "filename": "{step}", "save_last": False}}]
    if kill_at is not None:
        callbacks.append({"class_path": "tests.test_resume.KillAfterCheckpoint", "init_args": {"step": kill_at}})
    overlay = out / "shape.yaml"
    out.mkdir(parents=True, exist_ok=True)
    overlay.write_text(yaml.safe_dump({"trainer": {"callbacks": callbacks}}))
    return run(["fit", *cli_args(world, "configs/demo.yaml", extra=(
        "--config", str(overlay), "--trainer.fast_dev_run", "0", "--trainer.max_steps", "8",
        "--trainer.val_check_interval", "4", "--trainer.limit_val_batches", "2", "--trainer.limit_test_batches", "2",
        "--data.num_workers", "2", "--data.holdout_scenes", "1", "--data.train_slice_scenes", "1",
        "--competition.every_n_steps", "3", "--trainer.logger", "false", "--trainer.default_root_dir", str(out),
        "--model.test_output", str(out / "test.json"), "--test_after_fit", "true", *extra))])


def test_demo_shaped_run_killed_after_a_checkpoint_resumes_exactly(tiny_world, tmp_path):
    """Validation, workers and the held-out competition between the checkpoint and the next
    iteration do not move the training stream: the resumed run ends with the uninterrupted run's
    weights, competition history and test table."""
    import json

    full = _demo_shaped(tiny_world, tmp_path / "full")
    with pytest.raises((KeyboardInterrupt, SystemExit)):
        _demo_shaped(tiny_world, tmp_path / "killed", kill_at=4)
    ckpt = tmp_path / "killed" / "ckpt" / "step=4.ckpt"
    assert ckpt.is_file()
    resumed = _demo_shaped(tiny_world, tmp_path / "resumed", extra=("--ckpt_path", str(ckpt)))
    assert full.trainer.global_step == resumed.trainer.global_step == 8
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]
    comp = [next(c for c in r.trainer.callbacks if isinstance(c, Competition)) for r in (full, resumed)]
    assert comp[0].history == comp[1].history and len(comp[0].history) == 2
    tables = [json.loads((tmp_path / d / "test.json").read_text())["summary"] for d in ("full", "resumed")]
    assert tables[0] == tables[1]
