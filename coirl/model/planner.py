"""The planner: what training, ``coirl export`` and ``coirl sim`` all run.

One :class:`Planner` holds the shared image encoder (backbone + projection, paper s.3.1), the
optional temporal fusion and camera-motion matcher, and the actors (``"il"`` and/or ``"rl"``),
each with its own latent extractor, waypoint decoder, backward-planning attention and heads
(paper s.3.1-3.3). It knows nothing of losses, optimisers or Lightning.

Data flow of one frame::

    img [B, V, 3, H, W] (+ img_past [B, P, V, 3, H, W])
      -> encode_frames: feats [B, V, h*w, D] (encoder once, shared by every actor),
                        motion [B, k] (model.motion: frames T-1 and T on the ground)
      -> perceive(actor): tokens s [B, N_t, D] -> mu [B, n, 2], sigma [B, n] (stochastic actor)

Perception (``perception``, ``model.perception``; docs/perception.md): ``"cameras"`` (the paper,
the data flow above), ``"privileged"`` (:mod:`coirl.model.privileged`: the logged agents, the
drivable area and the ego's history) or ``"blind"`` (:mod:`coirl.model.blind`: the ego's speed,
acceleration and command). The last two read a frame's batch keys (:meth:`Planner.frame_inputs`)
in the place of ``img``, build no image backbone, and emit the same ``tokens [B, N_t, D]``
(``N_t = 6 x queries_per_view``, the camera path's), so the actors' planning, the world model,
the critic and the competition do not change::

    frame_inputs(batch) -> encode_frames: dict(feats, ...) (once, shared by every actor)
      -> perceive(actor): the actor's own tokenizer -> tokens s [B, N_t, D] -> mu, sigma

Temporal variant (``num_past_frames = P > 0``, ours; the data must load the same P):
``temporal_fusion="early"`` stacks frames T-1..T-P with frame T on the image channels before
the backbone; ``"tokens"`` encodes every past frame and fuses the latent tokens with a Linear
layer. ``motion="ground"`` (:mod:`coirl.model.motion`) compares frames T-1 and T on the flat
ground with no learned parameter; the actors embed its cost volume like an ego status.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn

from coirl.config import UserError, check_choice
from coirl.datamodules.schema import CAMERAS
from coirl.model import blind, privileged
from coirl.model.actor import EGO_STATUS, Actor, ego_status_features
from coirl.model.motion import MOTIONS, GroundMotion
from coirl.model.perception import DECODERS, ImageEncoder

TEMPORAL_FUSIONS: tuple[str, ...] = ("early", "tokens")
PERCEPTIONS: tuple[str, ...] = ("cameras", "privileged", "blind")
# The batch keys one frame's perception reads, per perception other than the cameras (frame T-3:
# the same keys with the suffix ``_prev``).
FRAME_KEYS: dict[str, tuple[str, ...]] = {"privileged": privileged.FRAME_KEYS, "blind": blind.FRAME_KEYS}


class Planner(nn.Module):
    """Shared encoder + actors. ``forward(img, lidar2img, cmd, img_past, ego_his)`` is the deployed
    planner: the plan ``[B, n, 2]`` (per-step displacements) of actor ``deploy``.

    Args:
        actors: the actors to build, name -> causal mask (``"none"``, ``"ar"``, ``"inverse"``).
        stochastic: the actors that get a stochastic (sigma) head: those an RL loss reads.
        deploy: the actor :meth:`forward` runs.
        The other arguments size the encoder and the actors (``coirl.module.CoIRLModule``
        documents them).
    """

    def __init__(
        self, actors: dict[str, str], stochastic: Iterable[str] = (), deploy: str = "il",
        # the shared encoder (LAW: Swin-T last stage, D = 256)
        backbone: str = "swin_t", backbone_weights: str | None = None,
        small_cnn_channels: tuple[int, ...] = (16, 32, 64, 128), embed_dims: int = 256,
        backbone_dropout: float = 0.0, backbone_drop_path: float = 0.2,
        # each actor's latent extractor, decoders and heads
        num_heads: int = 8, ffn_dims: int = 1024, dropout: float = 0.1, queries_per_view: int = 6,
        depth_bins: int = 64, depth_range: float = 61.2, depth_start: float = 1.0, decoder: str = "detr",
        n_steps: int = 6, n_modes: int = 3, sigma_min: float = 0.2, sigma_max: float = 5.0, sigma_bound: str = "clamp",
        # inputs beyond frame T
        num_past_frames: int = 0, temporal_fusion: str = "early", ego_status: str = "none", motion: str = "none",
        perception: str = "cameras",
    ) -> None:
        super().__init__()
        check_choice("model.perception", perception, PERCEPTIONS)
        if perception != "cameras" and (num_past_frames > 0 or motion != "none"):
            raise UserError(f"model.perception={perception!r} reads no camera frame: set data.num_past_frames 0 "
                            f"(got {num_past_frames}) and model.motion none (got {motion!r})")
        check_choice("model.temporal_fusion", temporal_fusion, TEMPORAL_FUSIONS)
        check_choice("model.ego_status", ego_status, tuple(EGO_STATUS))
        check_choice("model.motion", motion, MOTIONS)
        check_choice("model.query_decoder", decoder, DECODERS)
        if num_past_frames < 0:
            raise UserError(f"model.num_past_frames must be >= 0, got {num_past_frames}")
        if motion != "none" and num_past_frames < 1:
            raise UserError(f"model.motion={motion!r} compares frames T-1 and T: set data.num_past_frames >= 1")
        if deploy not in actors:
            raise UserError(f"model.deploy_actor={deploy!r}: the strategy has actors {sorted(actors)}")
        self.num_past_frames = num_past_frames
        self.ego_status = ego_status
        self.deploy = deploy
        self.perception = perception
        # Construction order is the parameters' draw order from the global RNG: encoder, actors,
        # temporal fusion (checkpoints and the reference step depend on it).
        if perception == "cameras":
            self.encoder: nn.Module = ImageEncoder(
                backbone=backbone, embed_dims=embed_dims, weights=backbone_weights,
                small_cnn_channels=tuple(small_cnn_channels), in_frames=1 + num_past_frames if temporal_fusion == "early" else 1,
                dropout=backbone_dropout, drop_path=backbone_drop_path,
            )
        else:
            self.encoder = privileged.PrivilegedEncoder(embed_dims) if perception == "privileged" else blind.BlindEncoder()
        num_tokens = len(CAMERAS) * queries_per_view  # the camera path's N_t, for every perception

        def tokenizer() -> nn.Module | None:
            """A new actor's own tokenizer (None: the camera path's latent extractor, built by the Actor)."""
            if perception == "privileged":
                return privileged.PrivilegedTokenizer(embed_dims, num_tokens, num_heads, ffn_dims, dropout)
            return blind.BlindTokenizer(embed_dims, num_tokens) if perception == "blind" else None

        latent = dict(embed_dims=embed_dims, queries_per_view=queries_per_view, num_heads=num_heads, ffn_dims=ffn_dims,
                      dropout=dropout, depth_bins=depth_bins, depth_range=depth_range, depth_start=depth_start)
        self.motion = GroundMotion() if motion == "ground" else None
        motion_dims = self.motion.out_dims if self.motion is not None else 0
        stochastic = set(stochastic)
        self.actors = nn.ModuleDict({
            name: Actor(embed_dims=embed_dims, n_steps=n_steps, n_modes=n_modes, mask=mask, num_heads=num_heads,
                        ffn_dims=ffn_dims, dropout=dropout, sigma_min=sigma_min, sigma_max=sigma_max, latent=latent,
                        stochastic=name in stochastic, ego_status_dims=EGO_STATUS[ego_status] + motion_dims,
                        decoder=decoder, sigma_bound=sigma_bound, tokenizer=tokenizer())
            for name, mask in sorted(actors.items())
        })
        self.temporal = (nn.Linear(embed_dims * (num_past_frames + 1), embed_dims)
                         if num_past_frames > 0 and temporal_fusion == "tokens" else None)

    @property
    def inputs(self) -> list[str]:
        """The deployed planner's inputs, in :meth:`forward`'s order (``coirl export``'s names)."""
        if self.perception != "cameras":
            raise UserError(f"model.perception={self.perception!r}: coirl export and coirl sim's model planner feed "
                            f"the camera inputs only; this planner reads the batch keys "
                            f"{', '.join(FRAME_KEYS[self.perception])} (Planner.plan_batch)")
        return ["img", *(["img_past"] if self.num_past_frames else []), "lidar2img", "cmd",
                *(["ego_his"] if self.ego_status != "none" else [])]

    def frame_inputs(self, batch: dict, prev: bool = False) -> dict[str, Tensor]:
        """What a perception other than the cameras reads of one frame of a schema batch: its
        :data:`FRAME_KEYS` of frame T, or of frame T-3 (``prev``: the keys with the suffix ``_prev``),
        under the frame-T names. (The camera path reads ``img`` and ``lidar2img`` instead.)"""
        if self.perception == "cameras":
            raise ValueError("Planner.frame_inputs: the camera path reads the batch's img and lidar2img")
        suffix = "_prev" if prev else ""
        missing = [k + suffix for k in FRAME_KEYS[self.perception] if k + suffix not in batch]
        if missing:
            raise UserError(f"model.perception={self.perception!r} needs the batch keys {', '.join(missing)} "
                            "(coirl.datamodules.schema)")
        return {k: batch[k + suffix] for k in FRAME_KEYS[self.perception]}

    def objective_batch(self, batch: dict) -> dict:
        """``batch`` as :func:`coirl.objective.training_objective` hands it to :meth:`perceive_all`:
        itself on the camera path; otherwise with ``img`` and ``img_prev`` replaced by the
        :meth:`frame_inputs` of frames T and T-3 (the objective passes them on as each frame's input)."""
        if self.perception == "cameras":
            return batch
        return {**batch, "img": self.frame_inputs(batch), "img_prev": self.frame_inputs(batch, prev=True)}

    def encode_frames(self, img: Tensor | dict, img_past: Tensor | None = None, lidar2img: Tensor | None = None) -> dict:
        """The shared encoder, run once per frame and reused by every actor.

        img ``[B, V, 3, H, W]`` (and ``img_past`` ``[B, P, V, 3, H, W]``) -> dict(feats
        ``[B, V, h*w, D]``, hw, img_hw, past ``[B, P, V, h*w, D]`` (token fusion) or None,
        motion ``[B, k]`` of ``model.motion`` from frames T-1 and T and ``lidar2img [B, V, 4, 4]``,
        or None). Other perceptions: img is the frame's :meth:`frame_inputs` -> their encoder's
        dict (feats and, privileged, the padding mask).
        """
        if self.perception != "cameras":
            if not isinstance(img, dict):
                raise ValueError(f"Planner(perception={self.perception!r}): a frame's input is its dict of "
                                 f"batch keys (Planner.frame_inputs), got {type(img).__name__}")
            return self.encoder(img)
        P = self.num_past_frames
        if P > 0 and (img_past is None or img_past.shape[1] != P):
            got = None if img_past is None else tuple(img_past.shape)
            raise UserError(f"model.num_past_frames={P} needs batches with 'img_past' of {P} frames, got {got} "
                            "(set data.num_past_frames to the same value)")
        past = None
        if self.temporal is None:
            feats, hw = self.encoder(img, img_past if P > 0 else None)
        else:
            feats, hw = self.encoder(img)
            past = self.encoder(img_past.flatten(0, 1))[0].unflatten(0, (img.shape[0], P))
        motion = None
        if self.motion is not None:
            if lidar2img is None:
                raise UserError("model.motion needs the frame's lidar2img")
            motion = self.motion(img, img_past[:, 0], lidar2img)
        return {"feats": feats, "hw": hw, "img_hw": tuple(img.shape[-2:]), "past": past, "motion": motion}

    def ego_input(self, frames: dict, ego_his: Tensor | None) -> Tensor | None:
        """What the actors' ego embedding reads ``[B, k]``: the ego status (``model.ego_status``,
        from ``ego_his [B, 2, 2]``) and the camera motion features (``frames["motion"]``),
        concatenated; None when both are off (the paper, LAW)."""
        status = None
        if self.ego_status != "none":
            if ego_his is None:
                raise UserError(f"model.ego_status={self.ego_status!r} needs the batch's ego_his_trajs")
            status = ego_status_features(ego_his, self.ego_status)
        parts = [x for x in (status, frames.get("motion")) if x is not None]
        return torch.cat(parts, dim=-1) if parts else None

    def perceive(self, actor: str, frames: dict, lidar2img: Tensor, cmd: Tensor, ego_his: Tensor | None = None) -> dict:
        """One actor on one encoded frame (:meth:`encode_frames`): latent tokens and plan.

        lidar2img ``[B, V, 4, 4]``, cmd ``[B, 3]`` -> dict(tokens ``[B, N_t, D]``, mu ``[B, n, 2]``,
        sigma ``[B, n]`` (stochastic actors), modes, wp, frames). Perceptions other than the
        cameras: the actor's own tokenizer reads ``frames`` (lidar2img unused).
        """
        net = self.actors[actor]
        if self.perception != "cameras":
            tokens = net.latent(frames)
            out = net.plan(tokens, cmd, self.ego_input(frames, ego_his))
            out["tokens"] = tokens
            out["frames"] = frames
            return out
        feats, hw, h_w = frames["feats"], frames["hw"], frames["img_hw"]
        tokens = net.encode(feats, hw, lidar2img, h_w)
        if self.temporal is not None:
            past = [net.encode(frames["past"][:, p], hw, lidar2img, h_w) for p in range(self.num_past_frames)]
            tokens = self.temporal(torch.cat([tokens, *past], dim=-1))
        out = net.plan(tokens, cmd, self.ego_input(frames, ego_his))
        out["tokens"] = tokens
        out["frames"] = frames
        return out

    def perceive_all(self, img: Tensor | dict, lidar2img: Tensor | None, cmd: Tensor, img_past: Tensor | None = None,
                     ego_his: Tensor | None = None, actors: Iterable[str] | None = None) -> dict[str, dict]:
        """Every actor of ``actors`` (default: all) on one frame, the encoder run once:
        ``{name: perceive(...)}``. ``img``: the views, or the frame's :meth:`frame_inputs`."""
        names = list(self.actors) if actors is None else list(actors)
        if not names:
            return {}
        frames = self.encode_frames(img, img_past, lidar2img)
        return {n: self.perceive(n, frames, lidar2img, cmd, ego_his) for n in names}

    def forward(self, img: Tensor | dict, lidar2img: Tensor | None, cmd: Tensor, img_past: Tensor | None = None,
                ego_his: Tensor | None = None) -> Tensor:
        """The deployed planner: actor ``deploy`` only. Returns displacements ``[B, n, 2]``."""
        return self.perceive_all(img, lidar2img, cmd, img_past, ego_his, actors=[self.deploy])[self.deploy]["mu"]

    def batch_inputs(self, batch: dict) -> tuple:
        """:meth:`forward`'s arguments for frame T of a schema batch."""
        img = batch["img"] if self.perception == "cameras" else self.frame_inputs(batch)
        return img, batch.get("lidar2img"), batch["ego_fut_cmd"], batch.get("img_past"), batch.get("ego_his_trajs")

    def plan_batch(self, batch: dict) -> dict[str, Tensor]:
        """Every actor's mean plan ``[B, n, 2]`` on frame T of a schema batch, the encoder run once."""
        outs = self.perceive_all(*self.batch_inputs(batch))
        return {name: o["mu"] for name, o in outs.items()}

    def deployed(self) -> Planner:
        """The deployed planner alone: a Planner that shares this one's encoder, motion matcher,
        temporal fusion and the ``deploy`` actor (same weights, no copy), without the other actor."""
        new = Planner.__new__(Planner)
        nn.Module.__init__(new)
        new.num_past_frames, new.ego_status, new.deploy = self.num_past_frames, self.ego_status, self.deploy
        new.perception = self.perception
        new.encoder, new.motion, new.temporal = self.encoder, self.motion, self.temporal
        new.actors = nn.ModuleDict({self.deploy: self.actors[self.deploy]})
        return new.train(self.training)

    def copy_il_into_rl(self) -> None:
        """Start the RL actor as the IL actor (``rl_init_from_il``): same starting point, so the
        competition's weight averaging interpolates within one basin. Copies every tensor the
        two actors share; the RL actor's own (the stochastic head, and the waypoint attention
        when only the RL actor has a mask) keep their initialisation."""
        il, rl = self.actors["il"], self.actors["rl"]
        own = set(rl.state_dict()) - set(il.state_dict())
        if any(not k.startswith(("stochastic_head.", "waypoint_attn.")) for k in own):
            raise RuntimeError(f"rl_init_from_il: the RL actor has tensors the IL actor lacks: {sorted(own)}")
        shared = {k: v for k, v in il.state_dict().items() if k in rl.state_dict()}
        rl.load_state_dict(shared, strict=False)
