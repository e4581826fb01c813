"""Actor: latent extractor, waypoint decoder, backward-planning attention, planning and stochastic heads.

Paper section 3.1 (actor modeling): ``s_w = CrossAttn(Q_w, s, s)``, ``tau_a = PlanningHead(s_w)``.
Section 3.2 (backward planning): one self-attention over the n waypoint features with an
inverse causal mask, so ``pi_i`` depends on ``s_{w, j >= i}``; forward AR (``j <= i``) is the
ablation. As in the authors' release the attention output replaces the features (no residual).
With mask ``"none"`` (LAW) there is no attention: it is not built, so that every built parameter
gets a gradient (plain DDP). :meth:`Actor.set_mask` builds it (fresh init) or drops it; call it
before the optimisers exist (the ``CausalMask`` callback does so in ``setup``).
Section 3.3, stochastic head (the release's ``waypoint_cov_head`` with
``simple_gaussian``): an MLP ``D -> D -> D -> n_modes`` on each waypoint feature, one sigma per step
per mode, ``softplus(x).clamp(sigma_min, sigma_max)`` (``sigma_bound="clamp"``, the release: no
gradient below the floor, so a sigma pushed under it stays there) or ``sigma_min + softplus(x)``
clamped at ``sigma_max`` (``"offset"``: the floor is approached, never crossed, with a gradient);
the command picks the mode, like the mean.
Only an actor that an RL loss reads has it (``stochastic=True``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from coirl.config import UserError
from coirl.model.perception import LatentExtractor, decode_queries, query_decoder, release_decoder

MASKS: tuple[str, ...] = ("none", "ar", "inverse")
SIGMA_BOUNDS: tuple[str, ...] = ("clamp", "offset")


def waypoint_mask(kind: str, n: int) -> Tensor | None:
    """Boolean attention mask over n waypoints (True = blocked), or None for ``"none"``.

    ``"inverse"``: step i sees steps j >= i (``tril(diagonal=-1)``);
    ``"ar"``: step i sees steps j <= i (``triu(diagonal=1)``).
    """
    if kind == "none":
        return None
    if kind == "inverse":
        return torch.tril(torch.ones(n, n), diagonal=-1).bool()
    if kind == "ar":
        return torch.triu(torch.ones(n, n), diagonal=1).bool()
    raise UserError(f"waypoint mask {kind!r} unknown; allowed: {', '.join(MASKS)}")


EGO_STATUS: dict[str, int] = {"none": 0, "velocity": 2, "history": 4}


def ego_status_features(ego_his_trajs: Tensor, kind: str, dt: float = 0.5) -> Tensor | None:
    """The ego-status input of ``model.ego_status`` (VAD / NAVSIM style; the paper uses none).

    ``ego_his_trajs [B, 2, 2]`` (the two past displacements, oldest first) ->
    ``"velocity"``: the current velocity ``[B, 2]`` (m/s, the last displacement / dt);
    ``"history"``: both past velocities ``[B, 4]``; ``"none"``: None.
    """
    if kind not in EGO_STATUS:
        raise UserError(f"model.ego_status={kind!r} is not one of {', '.join(EGO_STATUS)}")
    if kind == "none":
        return None
    if ego_his_trajs.dim() != 3 or ego_his_trajs.shape[1:] != (2, 2):
        raise ValueError(f"ego status needs ego_his_trajs [B, 2, 2], got {tuple(ego_his_trajs.shape)}")
    v = ego_his_trajs / dt
    return v[:, -1] if kind == "velocity" else v.flatten(1)


def mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers ``dims[0] -> ... -> dims[-1]`` with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """One planner (IL or RL actor) on top of the shared image features (or, with ``tokenizer``,
    of a frame's privileged or blind encoding: ``latent`` is then that per-actor tokenizer).

    ``forward(feats [B, V, hw, D], hw, lidar2img [B, V, 4, 4], img_hw, cmd [B, n_modes])`` returns
    ``dict(mu [B, n, 2], sigma [B, n], modes [B, n_modes, n, 2], wp [B, n, D], tokens [B, N_t, D])``;
    ``mu`` are the per-step displacements of the commanded mode, ``sigma`` its per-step std
    (only with ``stochastic=True``; a deterministic actor has no ``sigma`` key).

    Every mode's displacements are the planning head's output plus the buffer
    ``anchor [n_modes, n, 2]``: zeros by default (the paper's head), or a fixed trajectory
    per command set by the owner (``CoIRLModule(plan_anchor="mean")`` copies the training
    set's mean trajectory per command there, so the head learns a residual to it).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        n_steps: int = 6,
        n_modes: int = 3,
        mask: str = "none",
        num_heads: int = 8,
        ffn_dims: int = 1024,
        dropout: float = 0.1,
        sigma_min: float = 0.2,
        sigma_max: float = 5.0,
        latent: dict | None = None,
        stochastic: bool = True,
        ego_status_dims: int = 0,
        decoder: str = "detr",
        sigma_bound: str = "clamp",
        tokenizer: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if not 0 < sigma_min <= sigma_max:
            raise UserError(f"Actor: need 0 < sigma_min <= sigma_max, got {sigma_min}, {sigma_max}")
        self.n_steps = n_steps
        self.n_modes = n_modes
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        if sigma_bound not in SIGMA_BOUNDS:
            raise UserError(f"model.sigma_bound={sigma_bound!r} is not one of {', '.join(SIGMA_BOUNDS)}")
        self.sigma_min = sigma_min
        self.sigma_max = sigma_max
        self.sigma_bound = sigma_bound
        if tokenizer is not None:  # model.perception privileged / blind: tokens from that frame's encoding
            self.latent: nn.Module = tokenizer
        else:
            latent_kwargs = dict(embed_dims=embed_dims, num_heads=num_heads, ffn_dims=ffn_dims, dropout=dropout,
                                 decoder=decoder)
            latent_kwargs.update(latent or {})
            if latent_kwargs["embed_dims"] != embed_dims:
                raise ValueError("Actor: latent.embed_dims must equal the actor's embed_dims")
            self.latent = LatentExtractor(**latent_kwargs)
        self.decoder = decoder
        self.waypoint_queries = nn.Parameter(torch.randn(n_steps, embed_dims))  # N(0, 1), as nn.Embedding
        self.waypoint_decoder = (release_decoder(embed_dims, num_heads, ffn_dims, dropout)[0] if decoder == "release"
                                 else query_decoder(embed_dims, num_heads, ffn_dims, dropout, 1))
        self.waypoint_attn: nn.MultiheadAttention | None = None
        self.mask = "none"
        self.set_mask(mask)
        self.planning_head = mlp([embed_dims, embed_dims, embed_dims, n_modes * 2])
        self.stochastic_head = mlp([embed_dims, embed_dims, embed_dims, n_modes]) if stochastic else None
        self.register_buffer("anchor", torch.zeros(n_modes, n_steps, 2))
        # ego status (optional, not in the paper): an MLP embedding added to every waypoint feature
        self.ego_embed = mlp([ego_status_dims, embed_dims, embed_dims]) if ego_status_dims > 0 else None

    @property
    def stochastic(self) -> bool:
        """Whether the actor has the stochastic head (outputs ``sigma``)."""
        return self.stochastic_head is not None

    def set_mask(self, kind: str) -> None:
        """Switch the waypoint mask (``"none"``, ``"ar"`` or ``"inverse"``).

        The waypoint attention exists exactly while a mask is set: switching to ``"none"``
        drops it, switching from ``"none"`` builds a freshly initialised one (on the actor's
        device, ``requires_grad`` like the actor's other parameters). Switching between
        ``"ar"`` and ``"inverse"`` keeps its weights.
        """
        m = waypoint_mask(kind, self.n_steps)
        ref = self.waypoint_queries
        self.mask = kind
        if m is None:
            self.waypoint_attn = None
        elif self.waypoint_attn is None:
            attn = nn.MultiheadAttention(self.embed_dims, self.num_heads, batch_first=True)
            self.waypoint_attn = attn.to(device=ref.device, dtype=ref.dtype).requires_grad_(ref.requires_grad)
        if "attn_mask" in self._buffers:
            self._buffers["attn_mask"] = None if m is None else m.to(ref.device)
        else:
            self.register_buffer("attn_mask", m, persistent=False)

    def encode(self, feats: Tensor, hw: tuple[int, int], lidar2img: Tensor, img_hw: tuple[int, int]) -> Tensor:
        """Latent state ``tokens [B, N_t, D]`` from the camera features (the camera path's
        :class:`LatentExtractor`; a ``tokenizer`` given instead reads the frame's encoding in
        :meth:`coirl.model.planner.Planner.perceive`)."""
        return self.latent(feats, hw, lidar2img, img_hw)

    def waypoints(self, tokens: Tensor) -> Tensor:
        """Waypoint features ``s_w = CrossAttn(Q_w, s, s)``: ``tokens [B, N_t, D] -> [B, n, D]``.

        The content stream starts from the waypoint queries (LAW's decoder takes them as
        ``tgt``), so step i's feature knows it is step i. Started from zero, all n features
        read nearly the same tokens and came out equal (measured: std across the steps 0.000
        at initialisation), and the planning head gave every step the same displacement.
        """
        if self.decoder == "release":  # nn.TransformerDecoder: tgt = the queries, memory = the tokens
            return self.waypoint_decoder(self.waypoint_queries.unsqueeze(0).expand(tokens.shape[0], -1, -1), tokens)
        return decode_queries(self.waypoint_decoder, self.waypoint_queries, tokens, content_from_queries=True)

    def refine(self, wp: Tensor) -> Tensor:
        """Backward-planning / AR self-attention over ``wp [B, n, D]`` (output replaces it); identity for ``"none"``."""
        if self.waypoint_attn is None:
            return wp
        mask = self.attn_mask.to(wp.device)
        out, _ = self.waypoint_attn(wp, wp, wp, attn_mask=mask, need_weights=False)
        return out

    def heads(self, wp: Tensor, cmd: Tensor) -> dict[str, Tensor]:
        """Planning and stochastic heads on refined features ``wp [B, n, D]``; ``cmd [B, n_modes]`` one-hot."""
        b, n, _ = wp.shape
        if cmd.dim() != 2 or cmd.shape != (b, self.n_modes):
            raise ValueError(f"Actor: cmd must be one-hot [B={b}, {self.n_modes}], got {tuple(cmd.shape)}")
        modes = self.planning_head(wp).reshape(b, n, self.n_modes, 2).permute(0, 2, 1, 3)  # [B, M, n, 2]
        modes = modes + self.anchor.to(modes.dtype)
        idx = cmd.argmax(dim=-1)
        rows = torch.arange(b, device=wp.device)
        out = {"mu": modes[rows, idx], "modes": modes, "wp": wp}  # mu [B, n, 2]
        if self.stochastic_head is not None:
            raw = self.stochastic_head(wp)[rows, :, idx]  # [B, n, M] -> the commanded mode's [B, n]
            out["sigma"] = (F.softplus(raw).clamp(self.sigma_min, self.sigma_max) if self.sigma_bound == "clamp"
                            else (self.sigma_min + F.softplus(raw)).clamp(max=self.sigma_max))
        return out

    def plan_from_waypoints(self, wp: Tensor, cmd: Tensor) -> dict[str, Tensor]:
        """``refine`` then ``heads``: the part of ``plan`` after the waypoint decoder."""
        return self.heads(self.refine(wp), cmd)

    def plan(self, tokens: Tensor, cmd: Tensor, ego: Tensor | None = None) -> dict[str, Tensor]:
        """``tokens [B, N_t, D], cmd [B, n_modes] -> dict(mu, sigma, modes, wp)``.

        With ``ego_status_dims = k > 0`` the ego status ``ego [B, k]``
        (:func:`ego_status_features`) is embedded and added to every waypoint feature.
        """
        wp = self.waypoints(tokens)
        if self.ego_embed is not None:
            if ego is None or ego.shape != (tokens.shape[0], self.ego_embed[0].in_features):
                got = None if ego is None else tuple(ego.shape)
                raise ValueError(f"Actor: ego status [B, {self.ego_embed[0].in_features}] needed, got {got}")
            wp = wp + self.ego_embed(ego)[:, None]
        return self.plan_from_waypoints(wp, cmd)

    def forward(
        self, feats: Tensor, hw: tuple[int, int], lidar2img: Tensor, img_hw: tuple[int, int], cmd: Tensor
    ) -> dict[str, Tensor]:
        tokens = self.encode(feats, hw, lidar2img, img_hw)
        out = self.plan(tokens, cmd)
        out["tokens"] = tokens
        return out
