"""Dreaming critic V(s) (paper section 3.3; the release's critic sizes).

One learned value query, a 2-layer transformer decoder over the latent tokens, MLP D->D->D->1.
The caller feeds detached RL tokens (or imagined tokens from the world model).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from coirl.model.actor import mlp
from coirl.model.perception import transformer_decoder


class Critic(nn.Module):
    """``forward(tokens [*, N_t, D]) -> values [*]``."""

    def __init__(
        self,
        embed_dims: int = 256,
        num_layers: int = 2,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        dropout: float = 0.1,
        query_std: float = 0.02,
    ) -> None:
        super().__init__()
        self.embed_dims = embed_dims
        self.value_query = nn.Parameter(torch.randn(1, embed_dims) * query_std)  # the release: std 1
        self.decoder = transformer_decoder(embed_dims, num_heads, ffn_dims, dropout, num_layers)
        self.value_head = mlp([embed_dims, embed_dims, embed_dims, 1])

    def forward(self, tokens: Tensor) -> Tensor:
        if tokens.dim() < 2 or tokens.shape[-1] != self.embed_dims:
            raise ValueError(f"Critic: tokens must be [*, N_t, {self.embed_dims}], got {tuple(tokens.shape)}")
        lead = tokens.shape[:-2]
        mem = tokens.reshape(-1, *tokens.shape[-2:])
        q = self.value_query.unsqueeze(0).expand(mem.shape[0], -1, -1)
        v = self.value_head(self.decoder(q, mem)).reshape(lead)
        return v
