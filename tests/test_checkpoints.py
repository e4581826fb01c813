"""Checkpoints written before the redesign (tests/reference/ckpt_*_6daf8cc.ckpt: the module held
the encoder and actors itself) load into today's module, plan as they planned then, and test."""

from __future__ import annotations

import json

import pytest
import torch

from coirl.module import CoIRLModule
from tests.batch_factory import make_batch
from tests.conftest import REPO, cli_args

OLD = {name: REPO / "tests" / "reference" / f"ckpt_{name}_6daf8cc" for name in ("demo", "coirl")}


@pytest.mark.parametrize("name", sorted(OLD))
def test_old_checkpoint_loads_and_plans_as_before(name):
    want = json.loads(OLD[name].with_suffix(".json").read_text())
    m = CoIRLModule.load_from_checkpoint(str(OLD[name].with_suffix(".ckpt")), map_location="cpu").eval()
    old_keys = torch.load(str(OLD[name].with_suffix(".ckpt")), map_location="cpu", weights_only=False)["state_dict"]
    assert any(k.startswith("encoder.") for k in old_keys)  # the old layout, renamed on load
    assert all(k.startswith("planner.") for k in m.state_dict() if k.split(".")[0] in ("encoder", "actors", "planner"))
    b = make_batch(B=2, H=want["H"], W=want["W"], seed=3, past=want["past"])
    with torch.no_grad():
        plans = m.planner.plan_batch(b)
        deployed = m(b)
    for actor, plan in want["plans"].items():
        torch.testing.assert_close(plans[actor], torch.tensor(plan), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(deployed, torch.tensor(want["deployed"]), rtol=1e-5, atol=1e-6)


def test_old_checkpoint_runs_coirl_test(tiny_world, tmp_path, capsys):
    from coirl.cli import run

    out = tmp_path / "test.json"
    cli = run(["test", *cli_args(tiny_world, "configs/demo.yaml", extra=(
        "--trainer.fast_dev_run", "0", "--ckpt_path", str(OLD["demo"].with_suffix(".ckpt")),
        "--model.test_output", str(out), "--trainer.logger", "false", "--trainer.limit_test_batches", "2",
        "--trainer.default_root_dir", str(tmp_path)))])
    assert "IL actor (deployed)" in capsys.readouterr().out
    assert set(json.loads(out.read_text())["summary"]) == {"il", "rl", "const_vel", "mean_cmd"}
    ref = CoIRLModule.load_from_checkpoint(str(OLD["demo"].with_suffix(".ckpt")), map_location="cpu")
    for k, v in ref.state_dict().items():
        assert torch.equal(cli.model.state_dict()[k], v), k
