"""benchmarks/gpu_check.py, the GPU session's one script, runs end to end on CPU (``--cpu-smoke``):
the values it prints agree with each other and its table replaces only the marked section of a
copy of docs/performance.md (never the repository's file)."""

from __future__ import annotations

import copy
import math

import pytest

from benchmarks import gpu_check
from coirl.config import UserError
from tests.conftest import REPO

PERFORMANCE = REPO / "docs" / "performance.md"


def test_cpu_smoke_prints_consistent_values_and_replaces_only_the_gpu_section(tmp_path, capsys, monkeypatch):
    """The second run (its section replaces the first's) replays the first run's measurements
    (``measure_steps`` and ``latency``, recorded as they returned): everything else of ``main``
    runs again, and measuring twice would only repeat the first run's ~15 s of export and steps."""
    original = PERFORMANCE.read_text()
    assert original.count(gpu_check.BEGIN) == 1 and original.count(gpu_check.END) == 1
    out = tmp_path / "performance.md"
    out.write_text(original)
    recorded: dict[str, list] = {"measure_steps": [], "latency": []}

    def recording(name: str):
        real = getattr(gpu_check, name)

        def f(*args, **kwargs):
            result = real(*args, **kwargs)
            recorded[name].append(copy.deepcopy(result))
            return result
        return f

    for name in recorded:
        monkeypatch.setattr(gpu_check, name, recording(name))
    printed = gpu_check.main(["--cpu-smoke", "--out", str(out)])
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1] == "coirl_over_law_step_ratio_bf16: nan"  # fp32 only on CPU
    assert math.isnan(printed["coirl_over_law_step_ratio_bf16"])
    assert "card: CPU (smoke run)" in lines and "image: 96x56" in lines
    for b in (1, 2):
        tag = f"fp32_b{b}"
        law, coirl = printed[f"law_step_ms_{tag}"], printed[f"coirl_step_ms_{tag}"]
        assert law > 0 and coirl > 0
        assert printed[f"coirl_over_law_step_ratio_{tag}"] == pytest.approx(coirl / law)
        assert printed[f"coirl_samples_per_s_{tag}"] == pytest.approx(1e3 * b / coirl)
        assert math.isnan(printed[f"law_peak_gib_{tag}"])  # CUDA's allocator only
        share = {k.removeprefix(f"coirl_share_pct_{tag}_"): v for k, v in printed.items()
                 if k.startswith(f"coirl_share_pct_{tag}_")}
        forward = ["backbone", "latent_decoders", "world_model", "imagination", "critics", "rewards", "rest_of_forward"]
        assert list(share) == [*forward, "forward", "backward", "optimiser"]
        assert sum(share[k] for k in forward) == pytest.approx(100.0)
        assert share["forward"] + share["backward"] + share["optimiser"] == pytest.approx(100.0)
        for part in ("backbone", "latent_decoders", "world_model", "imagination", "critics", "rewards"):
            assert share[part] > 0, part  # every part was reached (imagination: the K x G world-model call)
    assert printed["coirl_over_law_step_ratio_fp32"] == printed["coirl_over_law_step_ratio_fp32_b1"]
    assert printed["planner_latency_ms_eager"] > 0 and printed["planner_latency_ms_torch_export"] > 0
    assert any(line.startswith("planner_latency_onnxruntime_note: not measured in the CPU smoke run") for line in lines)

    written = out.read_text()
    head, tail = original.split(gpu_check.BEGIN)[0], original.split(gpu_check.END)[1]
    assert written.startswith(head) and written.endswith(tail)  # only the marked section changed
    section = written[len(head):len(written) - len(tail)]
    assert "CPU smoke run of `benchmarks/gpu_check.py` (test sizes): not a measurement." in section
    assert f"python benchmarks/gpu_check.py --cpu-smoke --out {out}" in section
    rows = [line for line in section.splitlines() if line.startswith("| fp32 |")]
    assert [r.split(" | ")[1] for r in rows] == ["1", "2"]
    assert f"{printed['coirl_over_law_step_ratio_fp32_b1']:.3f}" in rows[0]
    assert PERFORMANCE.read_text() == original  # the repository's file untouched
    assert [len(v) for v in recorded.values()] == [2, 1]  # batch 1 and 2; one latency part

    for name, results in recorded.items():
        monkeypatch.setattr(gpu_check, name, lambda *a, _r=iter(results), **k: copy.deepcopy(next(_r)))
    again = gpu_check.main(["--cpu-smoke", "--out", str(out)])  # a second run replaces its own section
    rewritten = out.read_text()
    assert rewritten.count(gpu_check.BEGIN) == 1 and rewritten.count(gpu_check.END) == 1
    assert rewritten.startswith(head) and rewritten.endswith(tail)
    assert [line for line in rewritten.splitlines() if line.startswith("| fp32 |")] == rows
    assert {k: v for k, v in again.items() if k != "gpu_check_seconds"} == pytest.approx(
        {k: v for k, v in printed.items() if k != "gpu_check_seconds"}, nan_ok=True)


def test_gpu_check_bad_input_is_one_clear_error(tmp_path):
    with pytest.raises(UserError, match="--cpu-smoke needs --out"):
        gpu_check.main(["--cpu-smoke"])
    with pytest.raises(UserError, match=r"--image '640-384': expected WxH"):
        gpu_check.main(["--image", "640-384", "--cpu-smoke", "--out", str(tmp_path / "p.md")])
    if not gpu_check.DEVICE.type == "cuda":
        with pytest.raises(UserError, match="no CUDA device"):
            gpu_check.main(["--out", str(tmp_path / "p.md")])
    assert not (tmp_path / "p.md").exists()


def test_ort_runner_binds_inputs_and_output_on_the_device(tmp_path):
    """The ONNX Runtime runner of the latency part (IO binding, as on the GPU), on a two-input
    graph ``plan = img + cmd`` built directly (no export: the export is tests/test_export.py's)."""
    onnx = pytest.importorskip("onnx", reason="onnx not installed: pip install -e '.[onnx]'")
    pytest.importorskip("onnxruntime", reason="onnxruntime not installed: pip install -e '.[onnx]'")
    import torch
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Add", ["img", "cmd"], ["plan"])], "toy",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, [None, 3]) for n in ("img", "cmd")],
        [helper.make_tensor_value_info("plan", TensorProto.FLOAT, [None, 3])])
    path = tmp_path / "toy.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    run = gpu_check.ort_runner(path, ["img", "cmd"], "CPUExecutionProvider")
    a, b = torch.arange(6.0).reshape(2, 3), torch.full((2, 3), 0.5)
    assert torch.equal(run(a, b), a + b)
