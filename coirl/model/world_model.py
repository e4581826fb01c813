"""Latent world model (paper section 3.1, ``s'_hat = LatentWorldModel(s, tau_a)``; LAW's latent world model).

Each of the N_t tokens is concatenated with the flattened trajectory (2n numbers, not detached),
mapped by an MLP ``D+2n -> D -> D -> D`` and refined by a transformer decoder whose target and
memory are both that sequence; the output are the N_t predicted next-state tokens.

``residual`` (``model.wm_residual``; not the paper's, which is LAW's direct form above): the
prediction is the current tokens plus a change, ``s' = s + W x`` with ``W`` a linear map that
starts at zero, so an untrained world model is the copy predictor (next frame = this frame) and
learns only how the frame changes. Where the latent hardly changes between frames (privileged
perception: a copy predictor's error is ~1e-4, docs/imagination.md), the direct form has to
rebuild the whole latent through the MLP and the decoder and predicts worse than copying.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from coirl.model.actor import mlp
from coirl.model.perception import transformer_decoder


def broadcast_leading(tokens: Tensor, traj: Tensor) -> tuple[Tensor, Tensor]:
    """Broadcast ``tokens [*a, N, D]`` and ``traj [*b, n, 2]`` over their leading dims.

    Leading dims are aligned from the LEFT (``tokens [B, N, D]`` against ``traj [B, M, n, 2]``
    repeats the tokens over M), then broadcast as usual.
    """
    ta, tb = tokens.shape[:-2], traj.shape[:-2]
    if len(ta) < len(tb):
        tokens = tokens.reshape(*ta, *([1] * (len(tb) - len(ta))), *tokens.shape[-2:])
    elif len(tb) < len(ta):
        traj = traj.reshape(*tb, *([1] * (len(ta) - len(tb))), *traj.shape[-2:])
    try:
        lead = torch.broadcast_shapes(tokens.shape[:-2], traj.shape[:-2])
    except RuntimeError as err:
        raise ValueError(
            f"LatentWorldModel: tokens {tuple(tokens.shape)} and traj {tuple(traj.shape)} leading dims do not broadcast"
        ) from err
    return tokens.expand(*lead, *tokens.shape[-2:]), traj.expand(*lead, *traj.shape[-2:])


class LatentWorldModel(nn.Module):
    """``forward(tokens [*, N_t, D], traj [*, n, 2]) -> [*, N_t, D]`` (leading dims broadcast from the left)."""

    def __init__(
        self,
        embed_dims: int = 256,
        n_steps: int = 6,
        num_layers: int = 2,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        dropout: float = 0.1,
        residual: bool = False,
    ) -> None:
        super().__init__()
        self.n_steps = n_steps
        self.embed_dims = embed_dims
        self.fuse = mlp([embed_dims + 2 * n_steps, embed_dims, embed_dims, embed_dims])
        self.decoder = transformer_decoder(embed_dims, num_heads, ffn_dims, dropout, num_layers)
        self.change = None  # built last and only when residual: the direct form's parameters and draws stay as they were
        if residual:
            self.change = nn.Linear(embed_dims, embed_dims)
            nn.init.zeros_(self.change.weight)
            nn.init.zeros_(self.change.bias)

    def forward(self, tokens: Tensor, traj: Tensor) -> Tensor:
        if tokens.dim() < 2 or tokens.shape[-1] != self.embed_dims:
            raise ValueError(f"LatentWorldModel: tokens must be [*, N_t, {self.embed_dims}], got {tuple(tokens.shape)}")
        if traj.dim() < 2 or traj.shape[-2:] != (self.n_steps, 2):
            raise ValueError(f"LatentWorldModel: traj must be [*, {self.n_steps}, 2], got {tuple(traj.shape)}")
        tokens, traj = broadcast_leading(tokens, traj)
        lead = tokens.shape[:-2]
        n_tok = tokens.shape[-2]
        s = tokens.reshape(-1, n_tok, self.embed_dims)
        a = traj.reshape(-1, 1, 2 * self.n_steps).expand(-1, n_tok, -1)
        x = self.fuse(torch.cat([s, a.to(s.dtype)], dim=-1))
        x = self.decoder(x, x)
        if self.change is not None:
            x = s + self.change(x)
        return x.reshape(*lead, n_tok, self.embed_dims)
