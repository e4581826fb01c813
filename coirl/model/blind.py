"""Blind perception (``model.perception: blind``): the ego's speed, acceleration and command only.

The field's sanity check of the conventions (NAVSIM's ego-status MLP scores about 65 PDMS): a
planner that sees nothing of the scene. If it beats every camera planner in closed loop, a
convention (frames, timing, command, units) is the first suspect, before learning.

Shared, once per frame (:class:`BlindEncoder`, no parameter): :func:`blind_features` of the
ego's two past displacements and the command. Per actor (:class:`BlindTokenizer`, exchanged by
the competition): an MLP ``7 -> D -> N_t * D``, the latent tokens ``s [B, N_t, D]`` the world
model, the critic and the actor's planning read as they read the camera path's.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import torch
from torch import Tensor, nn

from coirl.model.actor import mlp

# The batch keys of one frame (frame T-3: the same with the suffix ``_prev``).
FRAME_KEYS: tuple[str, ...] = ("ego_his_trajs", "ego_fut_cmd")
BLIND_FEATURES = 7  # velocity (2), acceleration (2), command one-hot (3)
SPEED_SCALE, ACCEL_SCALE = 10.0, 5.0  # m/s, m/s^2: features of order 1
KEYFRAME_DT = 0.5


def blind_features(ego_his_trajs: Tensor, cmd: Tensor, dt: float = KEYFRAME_DT) -> Tensor:
    """``ego_his_trajs [B, 2, 2]`` (the two past displacements, oldest first), ``cmd [B, 3]`` ->
    ``[B, 7]``: the velocity ``d_T / dt`` / 10 m/s, the acceleration ``(d_T - d_{T-1}) / dt^2`` / 5 m/s^2
    (both in the ego's frame) and the command."""
    if ego_his_trajs.dim() != 3 or ego_his_trajs.shape[1:] != (2, 2):
        raise ValueError(f"blind perception: ego_his_trajs must be [B, 2, 2], got {tuple(ego_his_trajs.shape)}")
    if cmd.dim() != 2 or cmd.shape != (ego_his_trajs.shape[0], 3):
        raise ValueError(f"blind perception: ego_fut_cmd must be [B, 3], got {tuple(cmd.shape)}")
    vel = ego_his_trajs[:, -1] / dt
    accel = (ego_his_trajs[:, -1] - ego_his_trajs[:, 0]) / (dt * dt)
    return torch.cat([vel / SPEED_SCALE, accel / ACCEL_SCALE, cmd.to(vel.dtype)], dim=-1)


class BlindEncoder(nn.Module):
    """The shared part: ``forward(frame) -> dict(feats [B, 7])`` (:func:`blind_features`), no parameter."""

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        """None: there is no image backbone."""
        return iter(())

    def forward(self, frame: Mapping[str, Tensor]) -> dict[str, Tensor]:
        return {"feats": blind_features(frame["ego_his_trajs"], frame["ego_fut_cmd"])}


class BlindTokenizer(nn.Module):
    """One actor's tokens: ``forward(frames) -> [B, N_t, D]``, an MLP ``7 -> D -> N_t * D`` on ``frames["feats"]``."""

    def __init__(self, embed_dims: int, num_tokens: int) -> None:
        super().__init__()
        self.embed_dims, self._num_tokens = embed_dims, num_tokens
        self.mlp = mlp([BLIND_FEATURES, embed_dims, num_tokens * embed_dims])

    @property
    def num_tokens(self) -> int:
        return self._num_tokens

    @staticmethod
    def exchange_names() -> tuple[str, ...]:
        """Its submodules the competition exchanges between the actors."""
        return ("mlp",)

    def forward(self, frames: Mapping[str, Tensor]) -> Tensor:
        feats = frames["feats"]
        return self.mlp(feats).reshape(feats.shape[0], self._num_tokens, self.embed_dims)
