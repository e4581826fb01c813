"""``coirl export``: the deployed planner alone, as a ``torch.export`` program (or ONNX).

The exported planner is the image encoder (with the temporal fusion and the ground motion of
``model.motion`` where the model has them) and the deployed actor (``model.deploy_actor``):
no second actor, critic or world model. Inputs, batch size dynamic:

==========  ==========================  ==============================================
input       shape                       meaning (datamodules/schema.py)
==========  ==========================  ==============================================
img         [B, V, 3, H, W] float32     frame T, normalised
img_past    [B, P, V, 3, H, W] float32  frames T-1..T-P (only when P = num_past_frames > 0)
lidar2img   [B, V, 4, 4] float32        lidar -> pixel
cmd         [B, 3] float32              one-hot [right, left, straight]
ego_his     [B, 2, 2] float32           only with model.ego_status other than none
==========  ==========================  ==============================================

Output: the plan, per-step displacements ``[B, n, 2]`` (m, lidar frame), as ``forward`` of
:class:`coirl.model.planner.Planner` gives it.

    coirl export --ckpt_path runs/demo/version_0/checkpoints/last.ckpt --out planner.pt2
"""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import torch
from torch import Tensor, nn

from coirl.datamodules.schema import CAMERAS
from coirl.config import UserError, check_choice
from coirl.model.planner import Planner
from coirl.module import CoIRLModule

FORMATS = ("exported_program", "onnx")
# An ONNX file is one protobuf message, and protobuf stops at 2 GiB: planners whose weights fit
# under this (2 GiB less 64 MiB for the graph) are written as one self-contained file.
ONNX_INLINE_BYTES = 2**31 - 2**26


class DeployedPlanner(nn.Module):
    """The deployed :class:`~coirl.model.planner.Planner` alone (:meth:`Planner.deployed`: the
    encoder and the deployed actor, sharing the module's weights; eval mode), called with
    positional inputs in :attr:`inputs` order, as an exported program is."""

    def __init__(self, planner: Planner) -> None:
        super().__init__()
        self.planner = planner.deployed()
        self.deploy_actor = self.planner.deploy
        self.inputs = self.planner.inputs
        self.num_past_frames = self.planner.num_past_frames
        self.eval()

    def forward(self, img: Tensor, *rest: Tensor) -> Tensor:
        """Inputs in :attr:`inputs` order -> plan ``[B, n, 2]`` (``Planner.forward``)."""
        named = dict(zip(self.inputs[1:], rest))
        return self.planner(img, named["lidar2img"], named["cmd"], named.get("img_past"), named.get("ego_his"))


def export_planner(planner: DeployedPlanner, image_size: tuple[int, int], out: str | Path,
                   fmt: str = "exported_program") -> Path:
    """Write ``planner`` (:class:`DeployedPlanner`) to ``out`` for views of ``image_size`` (W, H); returns the path.

    Written atomically: an interrupted export leaves no half-written file under ``out``'s name.
    ONNX is one self-contained file when the weights fit under :data:`ONNX_INLINE_BYTES`
    (the demo model: about 2 MB); a larger model keeps its weights beside it in
    ``<out>.data``, which the model names, so the pair works in any folder as long as they move
    together."""
    check_choice("--format", fmt, FORMATS)
    device = next(planner.parameters()).device  # traced where it runs (a CUDA program keeps CUDA tensors)
    args = tuple(a.to(device) for a in example_inputs(planner, image_size, 2))
    batch = torch.export.Dim("batch", min=1, max=4096)
    shapes = ({0: batch}, tuple({0: batch} for _ in args[1:]))  # (img, *rest)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        if fmt == "exported_program":
            tmp = out.with_name(out.stem + ".partial" + out.suffix)
            program = torch.export.export(planner, args, dynamic_shapes=shapes)
            torch.export.save(program, str(tmp))
            tmp.replace(out)
            return out
        try:
            import onnx  # noqa: F401
            import onnxscript  # noqa: F401
        except ImportError as err:
            raise UserError(f"--format onnx needs the onnx extra ({err.name} is missing): "
                             "pip install -e '.[onnx]'") from err
        return _export_onnx(planner, args, shapes, out)


def weight_bytes(module: nn.Module) -> int:
    """Bytes of ``module``'s parameters and buffers (shared tensors once)."""
    seen = {t.data_ptr(): t.numel() * t.element_size() for t in (*module.parameters(), *module.buffers())}
    return sum(seen.values())


@contextlib.contextmanager
def quiet_onnx_exporter():
    """Drop two messages of the ONNX exporter that say nothing about the user's model: onnxscript's
    optimiser logs a warning for every Split it leaves unfolded (dozens per planner; the graph is
    correct, tests/test_export.py checks it in onnxruntime), and torch notes that the inputs share
    the one ``batch`` dimension, which is the intent."""
    import logging
    import warnings

    class Drop(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return not record.getMessage().startswith("Skipping constant folding for op")

    log, drop = logging.getLogger("onnxscript.optimizer._constant_folding"), Drop()
    log.addFilter(drop)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"# The axis name: .* will not be used", category=UserWarning)
            yield
    finally:
        log.removeFilter(drop)


def _export_onnx(planner: DeployedPlanner, args: tuple[Tensor, ...], shapes, out: Path) -> Path:
    """``planner`` traced to ONNX (the dynamo exporter) and written by :func:`save_onnx`, inline
    when its weights fit under :data:`ONNX_INLINE_BYTES`."""
    with quiet_onnx_exporter():
        program = torch.onnx.export(planner, args, input_names=planner.inputs, output_names=["plan"],
                                    dynamic_shapes=shapes, dynamo=True, verbose=False)
    return save_onnx(program, out, inline=weight_bytes(planner) < ONNX_INLINE_BYTES)


def save_onnx(program, out: Path, inline: bool) -> Path:
    """Write a ``torch.onnx.ONNXProgram`` to ``out``: one self-contained file when ``inline``,
    else the model and its weights in ``<out>.data`` (named in the model under that final name).
    Through a private folder beside ``out`` under ``out``'s own name, then moved into place: the
    data file first, so the model under ``out`` never names a missing one."""
    import shutil
    import tempfile

    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        with quiet_onnx_exporter():
            program.save(str(work / out.name), external_data=not inline)
        written = sorted(p.name for p in work.iterdir())
        expected = [out.name] if inline else [out.name, out.name + ".data"]
        if written != expected:
            raise RuntimeError(f"ONNX export wrote {written}, expected {expected}")
        data = out.with_name(out.name + ".data")
        if not inline:
            (work / data.name).replace(data)
        (work / out.name).replace(out)
        if inline and data.is_file():
            data.unlink()  # an earlier, larger model's weights: stale now
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out


def example_inputs(planner: DeployedPlanner, image_size: tuple[int, int], batch: int) -> tuple[Tensor, ...]:
    """Inputs in ``planner.inputs`` order for tracing and timing: random images, the synthetic
    world's camera rig (:func:`coirl.datamodules.synth.rig.rig_calibration`), a straight command."""
    from coirl.datamodules.synth.rig import rig_calibration

    w, h = image_size
    v = len(CAMERAS)
    lidar2img = torch.from_numpy(rig_calibration((w, h)).lidar2img()).float().expand(batch, v, 4, 4).contiguous()
    g = torch.Generator().manual_seed(0)
    named = {
        "img": torch.randn(batch, v, 3, h, w, generator=g),
        "img_past": torch.randn(batch, planner.num_past_frames, v, 3, h, w, generator=g),
        "lidar2img": lidar2img,
        "cmd": torch.nn.functional.one_hot(torch.full((batch,), 2), 3).float(),
        "ego_his": torch.zeros(batch, 2, 2),
    }
    return tuple(named[k] for k in planner.inputs)


def load_exported(path: str | Path) -> torch.nn.Module:
    """The planner of an ``exported_program`` file as a callable module."""
    return torch.export.load(str(path)).module()


def load_checkpoint(path: str | Path) -> tuple[CoIRLModule, dict]:
    """The module of a ``coirl fit`` checkpoint (no weight download) and the data settings it was
    trained with (``datamodule_hyper_parameters``; :func:`view_size` gives its views' size)."""
    ckpt = Path(path)
    if not ckpt.is_file():
        raise FileNotFoundError(f"--ckpt_path {ckpt}: no such checkpoint")
    state = torch.load(str(ckpt), map_location="cpu", weights_only=False)
    data = state.get("datamodule_hyper_parameters") or {}
    if "image_size" not in data:
        raise UserError(f"--ckpt_path {ckpt}: no data.image_size in the checkpoint (not written by coirl fit)")
    module = CoIRLModule.load_from_checkpoint(str(ckpt), map_location="cpu", backbone_weights=None)
    return module, data


def view_size(data: dict) -> tuple[int, int]:
    """(W, H) of the views a run's planner reads: ``data.image_size`` less ``data.crop_top`` rows."""
    return int(data["image_size"][0]), int(data["image_size"][1]) - int(data.get("crop_top", 0))


def export_main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="coirl export", description="write the deployed planner alone")
    ap.add_argument("--ckpt_path", required=True, help="a checkpoint written by coirl fit")
    ap.add_argument("--format", default="exported_program", choices=FORMATS)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    module, data = load_checkpoint(args.ckpt_path)
    planner = DeployedPlanner(module.planner)
    path = export_planner(planner, view_size(data), args.out, args.format)
    print(f"deployed planner ({planner.deploy_actor} actor, inputs {', '.join(planner.inputs)}) written to {path}")
