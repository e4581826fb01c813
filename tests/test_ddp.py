"""Two CPU ranks (gloo, ddp_spawn, plain DDP: no ``find_unused_parameters``): the competition
fires every step, weights stay bit-identical across ranks, and DDP validation metrics equal a
single-process validation on the same data. ``static_graph`` works too, also for a strategy
whose steps train different subsets (interval)."""

from __future__ import annotations

import json

import lightning.pytorch as pl
import pytest
from lightning.pytorch.strategies import DDPStrategy

from coirl.callbacks import Competition, EMACritic
from coirl.datamodules import NuScenesDataModule
from coirl.module import CoIRLModule
from tests.ddp_helpers import RankDigests, state_digest
from tests.test_module import TINY


def _dm(world) -> NuScenesDataModule:
    return NuScenesDataModule(dataroot=str(world), image_size=(64, 36), batch_size=2)


def _trainer(devices: int, root=None, static_graph: bool = False, **kw) -> pl.Trainer:
    # plain DDP: every parameter must get a gradient in every step (no find_unused_parameters)
    strategy = DDPStrategy(start_method="spawn", static_graph=static_graph) if devices > 1 else "auto"
    return pl.Trainer(accelerator="cpu", devices=devices, strategy=strategy, logger=False, enable_progress_bar=False,
                      enable_model_summary=False, enable_checkpointing=False, default_root_dir=root, **kw)


@pytest.mark.timeout(600)
def test_ddp_competition_keeps_ranks_identical(tiny_world, tmp_path):
    pl.seed_everything(0)
    model = CoIRLModule(**TINY, warmup_steps=2)
    digests = tmp_path / "digests.json"
    # min_gap < 0 <= D and a huge max_gap: every comparison soft-merges (winner from reduced scores)
    comp = Competition(every_n_steps=1, min_gap=-1.0, max_gap=1e9, p=0.5)
    trainer = _trainer(2, root=str(tmp_path), max_steps=4, limit_val_batches=0, callbacks=[EMACritic(), comp, RankDigests(str(digests))])
    trainer.fit(model, datamodule=_dm(tiny_world))
    ranks = json.loads(digests.read_text())
    assert [r["rank"] for r in ranks] == [0, 1]
    assert ranks[0]["comparisons"] == ranks[1]["comparisons"] == 4
    assert ranks[0]["history"] == ranks[1]["history"]
    assert all(h["action"] == "merge" for h in ranks[0]["history"])
    assert ranks[0]["digest"] == ranks[1]["digest"], "weights differ across ranks"
    # the main process received rank 0's weights
    assert state_digest(model) == ranks[0]["digest"]

    ddp_val = _trainer(2).validate(model, datamodule=_dm(tiny_world), verbose=False)[0]
    single_val = _trainer(1).validate(model, datamodule=_dm(tiny_world), verbose=False)[0]
    keys = [k for k in single_val if k.startswith("val/") and ("L2" in k or "Col" in k)]
    assert len(keys) >= 16
    for k in keys:
        assert ddp_val[k] == pytest.approx(single_val[k], rel=1e-5, abs=1e-6), k


@pytest.mark.timeout(600)
def test_ddp_holdout_competition_scores_shards_and_keeps_ranks_identical(tiny_world, tmp_path):
    pl.seed_everything(0)
    model = CoIRLModule(**TINY, warmup_steps=2)
    digests = tmp_path / "digests.json"
    comp = Competition(every_n_steps=1, min_gap=-1.0, max_gap=1e9, p=0.5, score="l2", score_on="holdout")
    dm = NuScenesDataModule(dataroot=str(tiny_world), image_size=(64, 36), batch_size=2, holdout_scenes=1)
    trainer = _trainer(2, root=str(tmp_path), static_graph=True, max_steps=2, limit_val_batches=0,
                       callbacks=[EMACritic(), comp, RankDigests(str(digests))])
    trainer.fit(model, datamodule=dm)
    ranks = json.loads(digests.read_text())
    assert ranks[0]["comparisons"] == ranks[1]["comparisons"] == 2
    assert ranks[0]["history"] == ranks[1]["history"]  # decided on the all-reduced shard scores
    assert all(h["score_il"] < 0 and h["score_rl"] < 0 and h["action"] == "merge" for h in ranks[0]["history"])
    assert ranks[0]["digest"] == ranks[1]["digest"], "weights differ across ranks"
