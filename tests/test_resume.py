"""A run stopped mid-epoch and resumed from its checkpoint ends with exactly the weights of an
uninterrupted run: optimisers, schedulers, step counters, data position, RNG, reference critic
and competition state all come back."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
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
