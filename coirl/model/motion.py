"""Ground motion: the ego's motion between frames T-1 and T, read from the cameras alone.

Not in the paper. LAW's temporal variant stacks or fuses frames and leaves the network to find
the motion; on 2 CPU cores and ~5 000 training samples a randomly initialised CNN does not find
it (the demo's camera planner stayed at the per-command mean, docs in the README). This module
compares the two frames explicitly, as visual odometry does, with no learned parameter:

1. Inverse perspective mapping. Both frames' pixels are sampled at ground points ``(x, y,
   ground_z)`` of the lidar frame (flat ground), each point in the camera where it falls nearest
   the image's centre column, through the frame's ``lidar2img`` (the rig is the same for T-1).
2. Candidate ego motions: forward distance ``d`` in ``[0, max_shift]`` (every ``res_y``) and yaw
   ``theta`` in ``yaws``. Under a candidate a ground point ``q`` of frame T lies at
   ``R(theta / 2) (R(theta / 2) q + (0, d))`` in frame T-1 (the ego advanced ``d`` along its mean
   heading). Sampling frame T on ``R(-theta / 2) g`` and frame T-1 on ``R(theta / 2) g'`` for a
   regular grid ``g`` and its forward extension ``g'`` makes every ``d`` a row shift.
3. Cost of a candidate: the mean over ground points seen in both frames of the clipped absolute
   difference of the grey levels (the mean of the normalised channels); ``clip`` bounds what an
   agent moving with the ego can add.

On the demo world (v3, 192 x 112 images) the hard argmin's forward distance is within 0.5 m of
the truth for 99.7 % of the 392 validation pairs (median error 0.07 m, none off by > 2 m) and for
97.6 % of the 1 092 training pairs (1.9 % off by > 2 m). Two defaults matter: the window's
half-width ``x_range`` of 6 m keeps to the ego's road (wider, the roadside grass has little
texture and the neighbouring lanes' cars move with the ego), and ``clip`` 0.3 bounds what a
uniform moving surface (a car's side) can add. The v3 measurement of the earlier defaults (x
+-12 m, clip 1.0): 89 % within 0.5 m, 7 % off by > 2 m on validation, 88 % / 7.5 % on training.
On world v2, whose ground had only a 0.2 m grain, 54 % were within 0.5 m.

``forward(img [B, V, 3, H, W], img_past [B, V, 3, H, W], lidar2img [B, V, 4, 4]) ->
features [B, out_dims]``: the costs standardised per sample (``[Y * S]``) and the soft-argmin
motion ``(d / 5 m, theta / 0.1 rad)`` and its hard argmin. The actors embed them like an ego
status (:class:`coirl.model.actor.Actor`, ``ego_status_dims``); they are not ego status, only
images and calibration enter. Computed without gradient, once per frame, shared by the actors.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

MOTIONS: tuple[str, ...] = ("none", "ground")
PROJ_CACHE = 64  # calibrations whose ground-point projection GroundMotion keeps


def _rotate(pts: Tensor, theta: float) -> Tensor:
    """Rotate points ``[N, 2]`` by ``theta`` (rad, counter-clockwise)."""
    c, s = math.cos(theta), math.sin(theta)
    return torch.stack([c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]], dim=-1)


def _project(lidar2img: Tensor, pts: Tensor, ground_z: float, h: int, w: int) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel of each ground point in its view: ``lidar2img [K, V, 4, 4]``, ``pts [N, 2]`` ->
    atlas column ``u [K, N]``, row ``v [K, N]``, ``valid [K, N]`` (see :func:`ground_sample`)."""
    p4 = torch.cat([pts, pts.new_full((len(pts), 1), ground_z), pts.new_ones(len(pts), 1)], dim=-1)  # [N, 4]
    uvw = torch.einsum("kvij,nj->kvni", lidar2img[:, :, :3].to(pts.dtype), p4)  # [K, V, N, 3]
    depth = uvw[..., 2]
    u = uvw[..., 0] / depth.clamp(min=1e-3)
    v = uvw[..., 1] / depth.clamp(min=1e-3)
    ok = (depth > 0.5) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    score = torch.where(ok, 1.0 - (u / w - 0.5).abs(), torch.full_like(u, -1.0))
    view = score.argmax(dim=1, keepdim=True)  # [K, 1, N]
    valid = ok.gather(1, view).squeeze(1)
    u = u.gather(1, view).squeeze(1) + view.squeeze(1).to(u.dtype) * w  # column in the views' atlas
    return u, v.gather(1, view).squeeze(1), valid


def ground_sample(img: Tensor, proj: tuple[Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor]:
    """Colours of ground points: ``img [B, V, C, H, W]`` at the pixels ``proj = (u, v, valid)``,
    each ``[B, N]``, of :func:`_project` -> ``values [B, C, N]``, ``valid [B, N]`` bool."""
    b, v, c, h, w = img.shape
    u, vv, valid = proj
    atlas = img.permute(0, 2, 3, 1, 4).reshape(b, c, h, v * w)  # views side by side [B, C, H, V*W]
    grid = torch.stack([u / (v * w) * 2 - 1, vv / h * 2 - 1], dim=-1).unsqueeze(1)  # [B, 1, N, 2]
    vals = F.grid_sample(atlas, grid.to(atlas.dtype), mode="bilinear", align_corners=False)
    return vals.squeeze(2), valid


class GroundMotion(nn.Module):
    """Flat-ground matching of frames T-1 and T (module docstring); no parameters.

    Args:
        x_range, y_range: the lidar-frame ground window (m) compared, x right, y forward.
        res_x, res_y: grid spacing (m); ``res_y`` is also the forward-distance step.
        max_shift: the largest forward distance tried (m per frame gap; 10 m = 20 m/s at 2 Hz).
        yaws: the yaw candidates (rad).
        ground_z: height of the ground in the lidar frame (m; nuScenes' LIDAR_TOP is ~1.84 m up).
        clip: per-point bound of the grey-level difference (normalised image units).
    """

    def __init__(
        self,
        x_range: tuple[float, float] = (-6.0, 6.0),
        y_range: tuple[float, float] = (-12.0, 12.0),
        res_x: float = 0.5,
        res_y: float = 0.25,
        max_shift: float = 10.0,
        yaws: tuple[float, ...] = (-0.2, -0.1, 0.0, 0.1, 0.2),
        ground_z: float = -1.84,
        clip: float = 0.3,
    ) -> None:
        super().__init__()
        if max_shift <= 0 or res_x <= 0 or res_y <= 0 or not yaws:
            raise ValueError("GroundMotion: need max_shift, res_x, res_y > 0 and at least one yaw")
        xs = torch.arange(x_range[0] + res_x / 2, x_range[1], res_x)
        ys = torch.arange(y_range[0] + res_y / 2, y_range[1], res_y)
        self.n_shift = int(round(max_shift / res_y)) + 1
        ys_ext = ys[0] + res_y * torch.arange(len(ys) + self.n_shift - 1)
        self.nx, self.ny = len(xs), len(ys)
        self.res_y, self.ground_z, self.clip = float(res_y), float(ground_z), float(clip)
        self.register_buffer("yaws", torch.tensor(yaws, dtype=torch.float32), persistent=False)
        grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij")[::-1], dim=-1).reshape(-1, 2)  # [ny*nx, 2]
        grid_ext = torch.stack(torch.meshgrid(ys_ext, xs, indexing="ij")[::-1], dim=-1).reshape(-1, 2)
        self.register_buffer("pts_now", torch.stack([_rotate(grid, -t / 2) for t in yaws]), persistent=False)
        self.register_buffer("pts_past", torch.stack([_rotate(grid_ext, t / 2) for t in yaws]), persistent=False)
        self._proj_cache: dict[tuple, tuple[Tensor, Tensor, Tensor]] = {}

    def project(self, lidar2img: Tensor, which: str, h: int, w: int) -> tuple[Tensor, Tensor, Tensor]:
        """``(u, v, valid)`` ``[B, N]`` of the ``which`` (``now`` / ``past``) ground points.

        Computed once per distinct calibration (entries rounded to 1e-3, i.e. < 0.02 px here) and
        kept for the next batches (``PROJ_CACHE`` calibrations): a fixed rig is projected once.
        """
        pts = self.pts_now if which == "now" else self.pts_past
        if torch.compiler.is_exporting():  # coirl export: one traced projection, no Python cache
            return _project(lidar2img, pts.flatten(0, 1), self.ground_z, h, w)
        key_rows = torch.round(lidar2img.flatten(1).double() * 1000).to(torch.int64)
        inverse = []
        for row in key_rows.cpu().numpy():
            key = (which, h, w, str(lidar2img.device), row.tobytes())
            if key not in self._proj_cache:
                if len(self._proj_cache) >= PROJ_CACHE:
                    self._proj_cache.pop(next(iter(self._proj_cache)))
                self._proj_cache[key] = tuple(t[0] for t in _project(
                    lidar2img[len(inverse):len(inverse) + 1], pts.flatten(0, 1), self.ground_z, h, w))
            inverse.append(self._proj_cache[key])
        return tuple(torch.stack([p[k] for p in inverse]) for k in range(3))

    @property
    def out_dims(self) -> int:
        """``Y * S + 4``: the standardised cost volume and the soft / hard argmin motion."""
        return len(self.yaws) * self.n_shift + 4

    def costs(self, img: Tensor, img_past: Tensor, lidar2img: Tensor) -> Tensor:
        """Matching cost of every candidate: ``[B, Y, S]`` (``S`` forward distances)."""
        b = img.shape[0]
        y = len(self.yaws)
        h, w = img.shape[-2:]
        now, ok_now = ground_sample(img, self.project(lidar2img, "now", h, w))
        past, ok_past = ground_sample(img_past, self.project(lidar2img, "past", h, w))
        c = now.shape[1]
        now = now.view(b, c, y, self.ny, self.nx)
        ok_now = ok_now.view(b, y, self.ny, self.nx)
        past = past.view(b, c, y, self.ny + self.n_shift - 1, self.nx)
        ok_past = ok_past.view(b, y, self.ny + self.n_shift - 1, self.nx)
        out = []
        for k in range(self.n_shift):  # forward distance k * res_y: a row shift of the past grid
            diff = (now - past[:, :, :, k:k + self.ny]).abs().squeeze(1).clamp(max=self.clip)  # [B, Y, ny, nx]
            m = (ok_now & ok_past[:, :, k:k + self.ny]).to(diff.dtype)
            out.append((diff * m).sum((-1, -2)) / m.sum((-1, -2)).clamp(min=1.0))
        return torch.stack(out, dim=-1)  # [B, Y, S]

    @torch.no_grad()
    def forward(self, img: Tensor, img_past: Tensor, lidar2img: Tensor) -> Tensor:
        if img.dim() != 5 or img_past.shape != img.shape:
            raise ValueError(f"GroundMotion: img and img_past must both be [B, V, 3, H, W], got "
                             f"{tuple(img.shape)} and {tuple(img_past.shape)}")
        grey = lambda x: x.float().mean(2, keepdim=True)  # noqa: E731  [B, V, 1, H, W]: a third of the work
        cost = self.costs(grey(img), grey(img_past), lidar2img.float())  # [B, Y, S]
        b, y, s = cost.shape
        flat = cost.flatten(1)
        z = (flat - flat.mean(1, keepdim=True)) / flat.std(1, keepdim=True).clamp(min=1e-6)
        d = self.res_y * torch.arange(s, device=z.device, dtype=z.dtype)
        cand_d, cand_t = d.repeat(y), self.yaws.to(z.dtype).repeat_interleave(s)  # [Y*S]
        p = torch.softmax(-4.0 * z, dim=1)
        best = flat.argmin(1)
        motion = torch.stack([(p * cand_d).sum(1) / 5.0, (p * cand_t).sum(1) / 0.1,
                              cand_d[best] / 5.0, cand_t[best] / 0.1], dim=1)
        return torch.cat([z, motion], dim=1)

    def estimate(self, img: Tensor, img_past: Tensor, lidar2img: Tensor) -> tuple[Tensor, Tensor]:
        """The hard-argmin motion: forward distance ``[B]`` (m) and yaw ``[B]`` (rad)."""
        f = self(img, img_past, lidar2img)
        return f[:, -2] * 5.0, f[:, -1] * 0.1
