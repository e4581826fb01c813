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


# One interpreter that has imported ``coirl fit``'s modules, forking a child per run (a line of
# JSON on stdin: the arguments and the log file; it answers the child's pid, then its exit status
# as subprocess reports it): a fresh Python with torch and Lightning is ~8 s of each ~13 s run.
# Each child is a process of its own, running ``coirl fit`` as the console does (sys.argv, main()).
FORK_SERVER = r"""
import json, os, sys
sys.argv[0] = "coirl"
from coirl.cli import main
import coirl.lightning_cli, coirl.module, lightning.pytorch  # what `coirl fit` imports on its way
for line in sys.stdin:
    job = json.loads(line)
    pid = os.fork()
    if pid == 0:
        fd = os.open(job["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        sys.argv = ["coirl", *job["args"]]
        code = 0
        try:
            main()
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:
            import traceback
            traceback.print_exc()
            code = 1
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    print(json.dumps({"pid": pid}), flush=True)
    print(json.dumps({"returncode": os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])}), flush=True)
"""


class FitProcesses:
    """``coirl fit`` runs of the demo config on the tiny world, each in a process of its own
    (forked by :data:`FORK_SERVER`, one at a time): epochs of 3 iterations, 9 in all,
    augmentation on, a checkpoint (``last.ckpt``) every iteration."""

    def __init__(self, world: Path) -> None:
        import subprocess
        import sys

        self.world = world
        self.server = subprocess.Popen([sys.executable, "-c", FORK_SERVER], stdin=subprocess.PIPE,
                                       stdout=subprocess.PIPE, text=True)

    def _answer(self, key: str):
        import json

        line = self.server.stdout.readline()
        assert line, f"the fork server exited ({self.server.poll()})"
        return json.loads(line)[key]

    def start(self, out: Path, *extra: str) -> int:
        """Starts one run writing under ``out``; returns its pid (:meth:`wait` for its end)."""
        import json

        from tests.conftest import cli_args

        args = cli_args(self.world, "configs/demo.yaml", extra=(
            "--trainer.fast_dev_run", "0", "--trainer.max_steps", "9", "--trainer.limit_train_batches", "3",
            "--trainer.limit_val_batches", "0", "--data.augment", "true", "--data.holdout_scenes", "1",
            "--competition.every_n_steps", "2", "--trainer.logger", "false", "--num_threads", "1",
            "--trainer.default_root_dir", str(out), "--model.test_output", str(out / "test.json"),
            "--trainer.limit_test_batches", "2", "--test_after_fit", "true", *extra))
        overlay = out / "ckpt.yaml"
        out.mkdir(parents=True, exist_ok=True)
        overlay.write_text("trainer:\n  callbacks:\n    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
                           f"      init_args: {{dirpath: {out / 'ckpt'}, every_n_train_steps: 1, save_last: true, save_top_k: 0}}\n")
        self.log = out / "fit.log"
        self.server.stdin.write(json.dumps({"args": ["fit", *args, "--config", str(overlay)], "log": str(self.log)}) + "\n")
        self.server.stdin.flush()
        return self._answer("pid")

    def wait(self) -> tuple[int, str]:
        """The last run's exit status (``-9``: SIGKILL) and output."""
        code = self._answer("returncode")
        return code, self.log.read_text()

    def run(self, out: Path, *extra: str) -> tuple[int, str]:
        self.start(out, *extra)
        return self.wait()

    def close(self) -> None:
        self.server.stdin.close()
        self.server.wait(timeout=60)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (the fork server reaps its children as they end)."""
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigkilled_fit_resumes_exactly(tiny_world, tmp_path):
    """``coirl fit`` SIGKILLed (no teardown, maybe in the middle of writing a checkpoint) as soon
    as its first ``last.ckpt`` exists, then resumed with ``--ckpt_path .../last.ckpt``, ends with
    the uninterrupted run's final weights and test table; the resume crosses an epoch boundary."""
    import contextlib
    import json
    import os
    import signal
    import time

    runs = FitProcesses(tiny_world)
    try:
        code, out = runs.run(tmp_path / "full")
        assert code == 0, out[-3000:]
        pid = runs.start(tmp_path / "killed")
        last = tmp_path / "killed" / "ckpt" / "last.ckpt"
        deadline = time.monotonic() + 600
        while not last.exists() and _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.02)
        with contextlib.suppress(ProcessLookupError):  # (ended on its own: the status below says how)
            os.kill(pid, signal.SIGKILL)
        code, out = runs.wait()
        assert code == -signal.SIGKILL, out[-3000:]
        step = torch.load(str(last), map_location="cpu", weights_only=False)["global_step"]  # a whole file (atomic)
        assert 1 <= step < 6, step  # at least one epoch boundary (3, 6) lies ahead
        code, out = runs.run(tmp_path / "resumed", "--ckpt_path", str(last))
        assert code == 0, out[-3000:]
    finally:
        runs.close()
    a = torch.load(str(tmp_path / "full" / "ckpt" / "last.ckpt"), map_location="cpu", weights_only=False)
    b = torch.load(str(tmp_path / "resumed" / "ckpt" / "last.ckpt"), map_location="cpu", weights_only=False)
    assert a["global_step"] == b["global_step"] == 9
    assert a["state_dict"].keys() == b["state_dict"].keys()
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    tables = [json.loads((tmp_path / d / "test.json").read_text())["summary"] for d in ("full", "resumed")]
    assert tables[0] == tables[1]
