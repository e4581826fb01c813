"""coirl export: the deployed planner alone, round trip through torch.export (coirl/export.py)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch

from coirl.export import DeployedPlanner, export_planner, load_exported
from coirl.cli import run
from tests.batch_factory import make_batch
from tests.test_module import DEMO_LIKE, tiny_module


def test_exported_planner_matches_the_eager_module_at_any_batch_size(tmp_path):
    """The exported program holds the encoder and the IL actor only, and agrees with
    ``CoIRLModule.forward`` to 1e-4 m at batch sizes other than the traced one. The plain tiny
    planner (no past frames, no ground motion): this is about the program's file, its inputs and
    its dynamic batch, and its trace takes a third of the demo shape's; the ONNX test below
    traces the demo's shape (early fusion, ground motion) through the same torch.export."""
    m = tiny_module().eval()
    planner = DeployedPlanner(m.planner)
    assert planner.inputs == ["img", "lidar2img", "cmd"]
    kept = {id(p) for p in planner.parameters()}
    assert kept.isdisjoint(id(p) for p in m.actors["rl"].parameters())
    assert kept.isdisjoint(id(p) for p in m.world_model.parameters())
    path = export_planner(planner, (96, 56), tmp_path / "planner.pt2")
    assert path.is_file() and not (tmp_path / "planner.partial.pt2").exists()
    program = load_exported(path)
    for B in (1, 3):
        b = make_batch(B=B, H=56, W=96, seed=B)
        with torch.no_grad():
            ref = m(b)
            out = program(b["img"], b["lidar2img"], b["ego_fut_cmd"])
        assert out.shape == (B, 6, 2)
        assert (out - ref).abs().max().item() < 1e-4
        assert ref.abs().max().item() > 1e-3  # not a trivially zero plan


def _onnxruntime():
    """onnxruntime, with the exporter's packages (the optional ``onnx`` extra; skipped, with the
    reason, without it)."""
    for name in ("onnx", "onnxscript"):
        pytest.importorskip(name, reason=f"{name} not installed: pip install -e '.[onnx]'")
    return pytest.importorskip("onnxruntime", reason="onnxruntime not installed: pip install -e '.[onnx]'")


def _check_in_onnxruntime(ort, path, m, inputs) -> None:
    """onnxruntime's plan from the model at ``path`` equals the eager module's to 1e-4 m at batch
    sizes 1 and 3 (the trace used 2), and is not trivially zero."""
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == inputs
    for B in (1, 3):
        b = make_batch(B=B, H=56, W=96, past=1, seed=B)
        with torch.no_grad():
            ref = m(b)
        feed = {"img": b["img"], "img_past": b["img_past"], "lidar2img": b["lidar2img"], "cmd": b["ego_fut_cmd"]}
        (out,) = session.run(None, {k: v.numpy() for k, v in feed.items()})
        assert out.shape == (B, 6, 2)
        assert abs(out - ref.numpy()).max() < 1e-4
        assert abs(ref).max().item() > 1e-3


def test_onnx_planner_inline_or_with_its_data_named_after_the_final_file(tmp_path, monkeypatch, caplog):
    """``--format onnx`` on the demo's model shape, traced once (an ONNX trace is most of this
    test's time):

    - a planner over the inline limit (here: the limit set to 0 bytes) keeps its weights in
      ``<out>.data``, named in the model under that final name (not the temporary one of the
      atomic write): the pair loads in onnxruntime after moving to another folder together;
    - the same program under the limit (the demo model is ~2 MB, far under protobuf's 2 GiB) is
      one self-contained file, which works after a move to another folder and name, and replaces
      the stale ``.data`` of an earlier, larger model of the same name;
    - onnxruntime's plan equals the eager module's to 1e-4 m at batch sizes other than the traced
      one, and the exporter logs no warnings (it logged one per unfolded Split:
      export.quiet_onnx_exporter)."""
    import onnx

    import coirl.export

    ort = _onnxruntime()
    programs = []
    save = coirl.export.save_onnx
    monkeypatch.setattr(coirl.export, "save_onnx", lambda program, out, inline: programs.append((program, inline))
                        or save(program, out, inline))
    limit = coirl.export.ONNX_INLINE_BYTES
    monkeypatch.setattr(coirl.export, "ONNX_INLINE_BYTES", 0)
    m = tiny_module(**DEMO_LIKE).eval()
    inputs = DeployedPlanner(m.planner).inputs
    caplog.set_level(logging.INFO)
    path = export_planner(DeployedPlanner(m.planner), (96, 56), tmp_path / "planner.onnx", fmt="onnx")
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    assert path == tmp_path / "planner.onnx" and [inline for _, inline in programs] == [False]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["planner.onnx", "planner.onnx.data"]
    model = onnx.load(str(path), load_external_data=False)
    assert {e.value for t in model.graph.initializer for e in t.external_data if e.key == "location"} == {
        "planner.onnx.data"}
    pair = tmp_path / "pair"
    pair.mkdir()
    for name in ("planner.onnx", "planner.onnx.data"):
        (tmp_path / name).rename(pair / name)
    _check_in_onnxruntime(ort, pair / "planner.onnx", m, inputs)

    assert coirl.export.weight_bytes(DeployedPlanner(m.planner)) < limit  # inline at the real limit
    (pair / "planner.onnx.data").rename(tmp_path / "planner.onnx.data")  # an earlier model's weights
    path = save(programs[0][0], tmp_path / "planner.onnx", inline=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pair", "planner.onnx"]
    assert all(not t.external_data for t in onnx.load(str(path), load_external_data=False).graph.initializer)
    (tmp_path / "elsewhere").mkdir()
    _check_in_onnxruntime(ort, path.rename(tmp_path / "elsewhere" / "moved.onnx"), m, inputs)


def test_onnx_export_is_inline_exactly_when_the_weights_fit(tmp_path, monkeypatch):
    """The inline decision without a trace (torch.onnx.export replaced by a program that writes
    what it is asked to): at the real limit the tiny planner is one file; with the limit at its
    weights' size (not under it) the weights go beside it, and an inline export afterwards drops
    that stale ``.data``."""
    import coirl.export

    _onnxruntime()

    class Program:
        def save(self, path, external_data):
            Path(path).write_text("model")
            if external_data:
                Path(path + ".data").write_text("weights")

    monkeypatch.setattr(torch.onnx, "export", lambda *a, **k: Program())
    planner = DeployedPlanner(tiny_module().eval().planner)
    out = tmp_path / "planner.onnx"
    monkeypatch.setattr(coirl.export, "ONNX_INLINE_BYTES", coirl.export.weight_bytes(planner))
    export_planner(planner, (96, 56), out, fmt="onnx")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["planner.onnx", "planner.onnx.data"]
    monkeypatch.setattr(coirl.export, "ONNX_INLINE_BYTES", coirl.export.weight_bytes(planner) + 1)
    export_planner(planner, (96, 56), out, fmt="onnx")
    assert [p.name for p in tmp_path.iterdir()] == ["planner.onnx"]


def test_inverse_4x4_is_linalg_inv():
    """The export path's closed-form inverse (ONNX has no inverse operator) against torch.linalg.inv."""
    from coirl.model.perception import inverse_4x4

    m = torch.randn(3, 6, 4, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(inverse_4x4(m), torch.linalg.inv(m), atol=1e-10)
    eye = inverse_4x4(m) @ m
    assert torch.allclose(eye, torch.eye(4, dtype=torch.float64).expand_as(eye), atol=1e-10)


def test_export_bad_input_is_one_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        run(["export", "--ckpt_path", str(tmp_path / "none.ckpt"), "--out", str(tmp_path / "p.pt2")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("coirl: error: --ckpt_path") and "none.ckpt" in err[0]
    with pytest.raises(ValueError, match="--format"):
        export_planner(DeployedPlanner(tiny_module().planner), (48, 32), tmp_path / "p.onnx", fmt="tflite")
