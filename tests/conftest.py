"""Shared fixtures: one tiny synthetic world (8 scenes, 2 per city, 10 keyframes) per run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("PYTHONHASHSEED", "0")
if os.environ.get("PYTEST_XDIST_WORKER"):  # `pytest -n 2`: one intra-op thread per worker, not 2 x the cores
    import torch

    torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
TINY_YAML = str(REPO / "tests" / "configs" / "tiny.yaml")


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """A prepared tiny world: ``<root>/v1.0-synth`` and its cache under ``<root>/cache``. One per
    run: under ``pytest -n N`` the first worker to ask writes it into the run's shared base folder
    (under a lock, marked complete last) and the others read it; tests only read it (a cache that
    another option needs is written atomically beside the others, datamodules/cache.py)."""
    import fcntl
    import shutil

    from coirl.datamodules import NuScenesDataModule
    from coirl.datamodules.synth import synthesize

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's folder, shared by its workers (each has its own below it)
    folder, root = base / "tiny_world", base / "tiny_world" / "world"
    with open(base / "tiny_world.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (folder / "complete").is_file():
            shutil.rmtree(folder, ignore_errors=True)  # a worker that failed half-way: start again
            folder.mkdir()
            synthesize(root, preset="demo", seed=0, scenes=8, keyframes=10, image_size=(64, 36), workers=2,
                       val_fraction=0.5)
            NuScenesDataModule(dataroot=str(root), image_size=(64, 36)).prepare_data()
            (folder / "complete").write_text("")
    return root


def cli_args(world: Path, *configs: str, extra: tuple[str, ...] = ()) -> list[str]:
    """``coirl fit`` arguments: the configs, the tiny overlay, the tiny world."""
    args: list[str] = []
    for c in configs:
        args += ["--config", str(REPO / c)]
    return [*args, "--config", TINY_YAML, "--data.dataroot", str(world), *extra]


def composed_config(*configs: str, extra: tuple[str, ...] = ()) -> dict:
    """The config ``coirl fit --config C ...`` composes (``--print_config``), as a dict, without
    the linked targets (they are not options of their own)."""
    from coirl.lightning_cli import LINKS, compose

    cfg = compose([a for c in configs for a in ("--config", str(REPO / c))] + list(extra))
    for _, target in LINKS:
        group, key = target.split(".")
        cfg[group].pop(key)
    return cfg


# The suite's longest tests (each 15-60 s on 2 cores, `--durations`), run first: pytest-xdist hands
# tests out in collection order, so a long test collected last stretched the run by its length
# while the other worker sat idle (6 min 3 s against 5 min of work per worker, 2026-12-21).
HEAVY_FIRST = (
    "tests/test_export.py::test_onnx_planner_inline_or_with_its_data",
    "tests/test_mutations.py::",
    "tests/test_demo_world.py::test_demo_preset_command_shares",
    "tests/test_resume.py::",
    "tests/test_gpu_check.py::",
    "tests/test_export.py::test_exported_planner_matches",
    "tests/test_ddp.py::",
    "tests/test_experiments.py::test_runner_writes",
    "tests/test_demo_output.py::test_demo_shaped_run",
    "tests/test_release_batch.py::test_two_ranks",
    "tests/test_rewards.py::test_rewards_and_metrics_do_not_import_each_other",
)


def pytest_collection_modifyitems(session, config, items) -> None:
    """Longest first (:data:`HEAVY_FIRST`, in its order), the rest in collection order."""
    def rank(item) -> int:
        return next((i for i, p in enumerate(HEAVY_FIRST) if item.nodeid.startswith(p)), len(HEAVY_FIRST))

    items[:] = sorted(items, key=rank)  # stable: same order on every worker
