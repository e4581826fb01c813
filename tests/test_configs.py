"""Every config in configs/ instantiates and runs one optimisation step (tiny sizes, tiny world)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
import yaml

from coirl.cli import run as main
from tests.conftest import REPO, cli_args
from tests.step_fingerprint import compare, fingerprint, load_reference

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
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the reference was written with one intra-op thread
    try:
        cli = main(["fit", *cli_args(tiny_world, config, extra=tuple(extra))])
    finally:
        torch.set_num_threads(threads)
    assert cli.trainer.global_step == 1
    assert all(torch.isfinite(p).all() for p in cli.model.parameters())
    assert cli.trainer.callback_metrics, "nothing was logged"
    got = fingerprint(cli)
    out = os.environ.get("COIRL_WRITE_REFERENCE")
    if out:  # python3 -m tests.step_fingerprint --write (serial)
        ref = load_reference()
        ref[config] = got
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(ref, indent=1, sort_keys=True) + "\n")
        return
    want = load_reference().get(config)
    assert want is not None, f"{config}: no reference step in tests/reference/one_step.json"
    assert compare(got, want) == []
