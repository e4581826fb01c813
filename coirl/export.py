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
:class:`coirl.module.CoIRLModule` gives it.

    coirl export --ckpt_path runs/demo/version_0/checkpoints/last.ckpt --out planner.pt2
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import Tensor, nn

from coirl.datamodules.schema import CAMERAS

FORMATS = ("exported_program", "onnx")


class DeployedPlanner(nn.Module):
    """Encoder + deployed actor of a :class:`CoIRLModule` (shares its weights; eval mode)."""

    def __init__(self, module) -> None:
        super().__init__()
        hp = module.hparams
        self.encoder = module.encoder
        self.actor = module.actors[hp.deploy_actor]
        self.temporal = module.temporal
        self.motion = module.motion
        self.num_past_frames = int(hp.num_past_frames)
        self.ego_status = str(hp.ego_status)
        self.inputs = ["img", *(["img_past"] if self.num_past_frames else []), "lidar2img", "cmd",
                       *(["ego_his"] if self.ego_status != "none" else [])]
        self.eval()

    def forward(self, img: Tensor, *rest: Tensor) -> Tensor:
        """Inputs in :attr:`inputs` order -> plan ``[B, n, 2]`` (CoIRLModule.perceive of one actor)."""
        from coirl.model.actor import ego_status_features

        named = dict(zip(self.inputs[1:], rest))
        img_past, lidar2img, cmd = named.get("img_past"), named["lidar2img"], named["cmd"]
        h_w = (img.shape[-2], img.shape[-1])
        if self.temporal is None:
            feats, hw = self.encoder(img, img_past)
        else:
            feats, hw = self.encoder(img)
        tokens = self.actor.encode(feats, hw, lidar2img, h_w)
        if self.temporal is not None:
            past = [self.actor.encode(self.encoder(img_past[:, p])[0], hw, lidar2img, h_w)
                    for p in range(self.num_past_frames)]
            tokens = self.temporal(torch.cat([tokens, *past], dim=-1))
        parts = []
        if self.ego_status != "none":
            parts.append(ego_status_features(named["ego_his"], self.ego_status))
        if self.motion is not None:
            parts.append(self.motion(img, img_past[:, 0], lidar2img))
        ego = torch.cat(parts, dim=-1) if parts else None
        return self.actor.plan(tokens, cmd, ego)["mu"]


def export_planner(module, image_size: tuple[int, int], out: str | Path, fmt: str = "exported_program") -> Path:
    """Write the deployed planner of ``module`` to ``out``; returns the path."""
    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r} is not one of {', '.join(FORMATS)}")
    planner = DeployedPlanner(module)
    args = _example(planner, image_size, 2)
    batch = torch.export.Dim("batch", min=1, max=4096)
    shapes = ({0: batch}, tuple({0: batch} for _ in args[1:]))  # (img, *rest)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".partial" + out.suffix)
    with torch.no_grad():
        if fmt == "exported_program":
            program = torch.export.export(planner, args, dynamic_shapes=shapes)
            torch.export.save(program, str(tmp))
        else:
            try:
                import onnx  # noqa: F401
            except ImportError as err:
                raise ValueError("--format onnx needs the onnx package (pip install onnx onnxscript)") from err
            torch.onnx.export(planner, args, str(tmp), input_names=planner.inputs, output_names=["plan"],
                              dynamic_shapes=shapes, dynamo=True)
    tmp.replace(out)  # atomic: an interrupted export leaves no half-written file
    return out


def _example(planner: DeployedPlanner, image_size: tuple[int, int], batch: int) -> tuple[Tensor, ...]:
    """Example inputs for tracing: random images, a nuScenes-like rig, a straight command."""
    from coirl.datamodules.synth.cameras import camera_rig

    w, h = image_size
    v = len(CAMERAS)
    rig = camera_rig((w, h))
    mats = []
    lidar2ego = torch.eye(4, dtype=torch.float64)
    lidar2ego[:3, :3] = torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    lidar2ego[:3, 3] = torch.tensor([0.943713, 0.0, 1.84023], dtype=torch.float64)
    for ch in CAMERAS:
        cam = rig[ch]
        ego2cam = torch.eye(4, dtype=torch.float64)
        R = torch.from_numpy(cam.R)
        ego2cam[:3, :3] = R.T
        ego2cam[:3, 3] = -R.T @ torch.from_numpy(cam.t)
        K = torch.eye(4, dtype=torch.float64)
        K[:3, :3] = torch.from_numpy(cam.K)
        mats.append(K @ ego2cam @ lidar2ego)
    lidar2img = torch.stack(mats).float().expand(batch, v, 4, 4).contiguous()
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


def export_main(argv: list[str]) -> None:
    from coirl.module import CoIRLModule

    ap = argparse.ArgumentParser(prog="coirl export", description="write the deployed planner alone")
    ap.add_argument("--ckpt_path", required=True, help="a checkpoint written by coirl fit")
    ap.add_argument("--config", default=None, help="accepted for symmetry with fit/test; the checkpoint decides")
    ap.add_argument("--format", default="exported_program", choices=FORMATS)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    ckpt = Path(args.ckpt_path)
    if not ckpt.is_file():
        raise FileNotFoundError(f"--ckpt_path {ckpt}: no such checkpoint")
    state = torch.load(str(ckpt), map_location="cpu", weights_only=False)
    data = state.get("datamodule_hyper_parameters") or {}
    if "image_size" not in data:
        raise ValueError(f"--ckpt_path {ckpt}: no data.image_size in the checkpoint (not written by coirl fit)")
    module = CoIRLModule.load_from_checkpoint(str(ckpt), map_location="cpu", backbone_weights=None)
    path = export_planner(module, tuple(int(x) for x in data["image_size"]), args.out, args.format)
    print(f"deployed planner ({module.hparams.deploy_actor} actor, inputs {', '.join(DeployedPlanner(module).inputs)}) "
          f"written to {path}")
