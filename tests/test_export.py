"""coirl export: the deployed planner alone, round trip through torch.export (coirl/export.py)."""

from __future__ import annotations

import pytest
import torch

from coirl.export import DeployedPlanner, export_planner, load_exported
from coirl.cli import run
from tests.batch_factory import make_batch
from tests.test_module import DEMO_LIKE, tiny_module


def test_exported_planner_matches_the_eager_module_at_any_batch_size(tmp_path):
    """The demo's model shape (early fusion, ground motion, backward planning): the exported
    program holds the encoder and the IL actor only, and agrees with ``CoIRLModule.forward``
    to 1e-4 m at batch sizes other than the traced one."""
    m = tiny_module(**DEMO_LIKE).eval()
    planner = DeployedPlanner(m)
    assert planner.inputs == ["img", "img_past", "lidar2img", "cmd"]
    kept = {id(p) for p in planner.parameters()}
    assert kept.isdisjoint(id(p) for p in m.actors["rl"].parameters())
    assert kept.isdisjoint(id(p) for p in m.world_model.parameters())
    path = export_planner(m, (96, 56), tmp_path / "planner.pt2")
    assert path.is_file() and not (tmp_path / "planner.partial.pt2").exists()
    program = load_exported(path)
    for B in (1, 3):
        b = make_batch(B=B, H=56, W=96, past=1, seed=B)
        with torch.no_grad():
            ref = m(b)
            out = program(b["img"], b["img_past"], b["lidar2img"], b["ego_fut_cmd"])
        assert out.shape == (B, 6, 2)
        assert (out - ref).abs().max().item() < 1e-4
        assert ref.abs().max().item() > 1e-3  # not a trivially zero plan


def test_export_bad_input_is_one_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        run(["export", "--ckpt_path", str(tmp_path / "none.ckpt"), "--out", str(tmp_path / "p.pt2")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("coirl: error: --ckpt_path") and "none.ckpt" in err[0]
    with pytest.raises(ValueError, match="--format"):
        export_planner(tiny_module(), (48, 32), tmp_path / "p.onnx", fmt="tflite")
