"""Every config in configs/ instantiates and runs one optimisation step (tiny sizes, tiny world)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from coirl.cli import run as main
from tests.conftest import REPO, cli_args

def _is_plan(path: Path) -> bool:
    """Experiment plans (coirl experiments) are not trainer configs."""
    return "runs" in (yaml.safe_load(path.read_text()) or {})


CONFIGS = sorted(
    str(p.relative_to(REPO)) for p in (REPO / "configs").rglob("*.yaml") if "pieces" not in p.parts and not _is_plan(p)
)


def test_every_config_is_listed():
    assert "configs/coirl.yaml" in CONFIGS and "configs/demo.yaml" in CONFIGS and len(CONFIGS) > 25


@pytest.mark.parametrize("config", CONFIGS)
def test_config_runs_one_step(config, tiny_world, tmp_path, capsys):
    extra = ["--trainer.default_root_dir", str(tmp_path), "--test_after_fit", "false"]
    if config == "configs/ddp.yaml":  # DDP itself is tested with 2 CPU ranks in test_ddp.py
        extra += ["--trainer.accelerator", "cpu", "--trainer.devices", "1", "--trainer.strategy", "auto",
                  "--trainer.precision", "32-true"]
    if "longtail" in config:  # the token file restricts the test split only; fit must not need it
        extra += ["--data.token_file", str(tmp_path / "missing_tokens.txt")]
    cli = main(["fit", *cli_args(tiny_world, config, extra=tuple(extra))])
    assert cli.trainer.global_step == 1
    assert all(torch.isfinite(p).all() for p in cli.model.parameters())
    assert cli.trainer.callback_metrics, "nothing was logged"
