"""CoIRLModule: wires perception, the IL and RL actors, the latent world model
and the critic into one LightningModule (paper section 3; REFERENCE sections 1-2).

The model parts are plain ``nn.Module``s (``coirl.model``); this module owns the
losses, optimisers and schedules.  Callbacks touch it only through this small
surface: ``actors`` (``ModuleDict`` with ``"il"`` and/or ``"rl"``),
``critic``, ``reference_critic``, ``world_model``, ``il_name``/``rl_name`` and
the ``outputs`` dict returned by :meth:`training_step` (``plans``, ``sigma``, ``diag``).

Integration strategies (paper Table "IL-RL integration", option ``strategy``):

==============  ============================================  =====================
strategy        what is trained                               actors
==============  ============================================  =====================
decoupled       IL actor by L_IL, RL actor by L_RL (default)  il, rl
loss_merging    one actor by L_IL + L_RL                      il
interval        one actor, L_IL on even, L_RL on odd steps    il
two_stage       one actor, L_IL before ``rl_start_step``,     il
                L_RL (+ alpha L_wm) after
pure_il         LAW: L_IL only                                il
pure_rl         one actor by L_RL, world model by alpha L_wm  rl
==============  ============================================  =====================

Temporal variant (``num_past_frames = P > 0``, ours; the data must load the same P):
``temporal_fusion="early"`` (default) stacks frames T-1..T-P with frame T on the image
channels before the backbone; ``"tokens"`` encodes every past frame and fuses the latent
tokens with a Linear layer. Frame T-3 of the world-model loss gets its own past frames
(``img_prev_past``), so both fusions see real motion on both frames.
``motion="ground"`` (ours, :mod:`coirl.model.motion`) also compares frames T-1 and T on the
flat ground with no learned parameter; the actors embed its cost volume like an ego status.

Frame T-3 (paper s.3.1; REFERENCE s.1) is perceived once per step (encoder once, each
actor that needs it once) and serves the world-model loss and, with ``prev_frame_loss``
(default, as both releases), its own supervision: L_imi of the IL actor's T-3 plan
(``imi_prev``, the releases' ``prev_frame_loss_waypoint``) and beta L_bc of the RL actor
on T-3 (``bc_prev``, CoIRL-AD's ``prev_frame_loss_rl_bc``). Which actor is the IL and
which the RL one follows ``il_name`` / ``rl_name`` and ``active_losses``.

Policy gradient (``pg_estimator``): ``score_function`` (default) is the paper's equation,
log pi at detached samples; ``release`` reproduces the authors' arithmetic (rsample, log_prob
of the non-detached group, unbiased z-score), whose actor loss has zero gradient, so its RL
actor learns from beta L_bc and the competition only (:mod:`coirl.rl.sampling` gives the
details). PPO-lite samples the behaviour policy and supports ``score_function`` only.

Every step does ONE backward of the sum of the active losses. Plain DDP (no
``find_unused_parameters``) needs every built parameter to take part in it, so only what a
loss reads is built: the stochastic head only on the actor an RL loss reads, the waypoint
attention only with a mask, the critic only for the RL methods that read it, ``q_fuse`` only
for CQL. Steps that train a subset (``interval``, ``two_stage``, RL off before
``rl_start_step``) touch the idle parameters with a zero-weighted term under DDP and clear
their gradients again before the optimiser step (:meth:`CoIRLModule.touch_idle_parameters`),
so every rank, and a single process, steps exactly the same parameters (REFERENCE section 5).
"""

from __future__ import annotations

import copy
import math
import os
import random
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor, nn

from coirl.baselines import constant_velocity, mean_per_command
from coirl.metrics import PlanningMetrics, planning_errors
from coirl.model import Actor, Critic, ImageEncoder, LatentWorldModel
from coirl.model.actor import EGO_STATUS, ego_status_features
from coirl.model.motion import MOTIONS, GroundMotion
from coirl.rewards import RewardConfig, compute_rewards
from coirl.rl import advantages as adv_fns
from coirl.rl import losses as L
from coirl.rl.sampling import ESTIMATORS, LOG_PROBS, gaussian_log_prob, naive_sample, step_aware_sample
from coirl.schedule import warmup_cosine

STRATEGIES = ("decoupled", "loss_merging", "interval", "two_stage", "pure_il", "pure_rl")
RL_METHODS = ("adcgs", "pggs", "ppo_lite", "cql")
SAMPLINGS = ("step_aware", "naive")
NAN_POLICIES = ("raise", "skip")
TEMPORAL_FUSIONS = ("early", "tokens")
PLAN_ANCHORS = ("none", "mean")
PG_ESTIMATORS = ESTIMATORS
CRITIC_METHODS = ("adcgs", "ppo_lite", "cql")  # the RL methods that read a critic (pggs does not)


def _reached_leaves(loss: Tensor) -> set[int]:
    """``id``s of the leaf tensors (parameters) into which ``loss``'s backward accumulates
    gradients: a walk over its autograd graph."""
    seen: set = set()
    stack = [loss.grad_fn]
    leaves: set[int] = set()
    while stack:
        fn = stack.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        var = getattr(fn, "variable", None)  # AccumulateGrad nodes hold their leaf
        if var is not None:
            leaves.add(id(var))
        stack.extend(nxt for nxt, _ in fn.next_functions)
    return leaves


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"model.{name}={value!r} is not one of {', '.join(allowed)}")


class CoIRLModule(pl.LightningModule):
    """CoIRL-AD (and LAW with ``strategy: pure_il``) as a LightningModule."""

    def __init__(
        self,
        # perception (REFERENCE s.1)
        backbone: str = "swin_t",
        backbone_weights: str | None = None,
        small_cnn_channels: tuple[int, ...] = (16, 32, 64, 128),
        embed_dims: int = 256,
        num_heads: int = 8,
        ffn_dims: int = 1024,
        dropout: float = 0.1,
        queries_per_view: int = 6,
        depth_bins: int = 64,
        depth_range: float = 61.2,
        wm_layers: int = 2,
        critic_layers: int = 2,
        num_past_frames: int = 0,
        temporal_fusion: str = "early",
        # planning (REFERENCE s.2)
        n_steps: int = 6,
        n_modes: int = 3,
        il_mask: str = "none",
        rl_mask: str = "inverse",
        sigma_min: float = 0.2,
        sigma_max: float = 5.0,
        plan_anchor: str = "none",
        prev_frame_loss: bool = True,
        ego_status: str = "none",
        motion: str = "none",
        # integration and RL (paper s.3.3-3.4, Appendix)
        strategy: str = "decoupled",
        rl_start_step: int = 0,
        rl_init_from_il: bool = False,
        rl_method: str = "adcgs",
        sampling: str = "step_aware",
        pg_estimator: str = "score_function",
        group_size: int = 32,
        alpha: float = 0.2,
        wm_state_grad: bool = True,
        gamma: float = 0.5,
        beta: float = 0.005,
        rl_weight: float = 1.0,
        critic_weight: float = 1.0,
        ppo_clip: float = 0.2,
        cql_alpha: float = 1.0,
        reward: dict[str, Any] | None = None,
        # optimisation (REFERENCE s.1)
        lr: float = 5e-5,
        rl_lr: float | None = None,
        weight_decay: float = 0.01,
        backbone_lr_mult: float = 0.1,
        warmup_steps: int = 500,
        warmup_ratio: float = 1.0 / 3.0,
        min_lr_ratio: float = 1e-3,
        grad_clip: float | None = 35.0,
        nan_policy: str = "raise",
        # evaluation
        deploy_actor: str = "il",
        metric_protocol: str = "raster",
        metric_averaging: str = "stp3",
        test_output: str | None = None,
        log_figures: bool = True,
    ) -> None:
        super().__init__()
        _check_choice("strategy", strategy, STRATEGIES)
        _check_choice("rl_method", rl_method, RL_METHODS)
        _check_choice("sampling", sampling, SAMPLINGS)
        _check_choice("nan_policy", nan_policy, NAN_POLICIES)
        _check_choice("temporal_fusion", temporal_fusion, TEMPORAL_FUSIONS)
        _check_choice("plan_anchor", plan_anchor, PLAN_ANCHORS)
        _check_choice("pg_estimator", pg_estimator, PG_ESTIMATORS)
        if pg_estimator == "release" and rl_method == "ppo_lite":
            raise ValueError("model.pg_estimator='release' takes log pi at reparameterised samples of the current "
                             "policy; model.rl_method='ppo_lite' samples the behaviour policy: use pg_estimator "
                             "score_function with it")
        if pg_estimator == "release" and group_size < 2:
            raise ValueError(f"model.pg_estimator='release' z-scores with the unbiased std: model.group_size must be "
                             f">= 2, got {group_size}")
        if plan_anchor == "mean" and n_modes != 3:
            raise ValueError(f"model.plan_anchor='mean' needs n_modes=3 (one mean trajectory per command), got {n_modes}")
        if num_past_frames < 0:
            raise ValueError(f"model.num_past_frames must be >= 0, got {num_past_frames}")
        # Evaluation options are not hyperparameters: LightningCLI re-applies a checkpoint's
        # hyperparameters over the command line, and these must stay choosable at test time.
        self.save_hyperparameters(ignore=["metric_protocol", "metric_averaging", "test_output", "log_figures"])
        self.metric_protocol, self.metric_averaging = metric_protocol, metric_averaging
        self.test_output, self.log_figures = test_output, log_figures
        self.automatic_optimization = False
        try:
            self.reward_cfg = RewardConfig(**(reward or {}))
        except TypeError as err:
            raise ValueError(f"model.reward: {err}") from None

        # Who plays which role (see the module docstring's table).
        self.il_name: str | None = None if strategy == "pure_rl" else "il"
        if strategy == "decoupled":
            self.rl_name: str | None = "rl"
        elif strategy in ("loss_merging", "interval", "two_stage"):
            self.rl_name = "il"
        elif strategy == "pure_rl":
            self.rl_name = "rl"
        else:
            self.rl_name = None
        names = sorted({n for n in (self.il_name, self.rl_name) if n is not None})
        if deploy_actor not in names:
            raise ValueError(f"model.deploy_actor={deploy_actor!r}: strategy {strategy!r} has actors {names}")

        self.encoder = ImageEncoder(
            backbone=backbone, embed_dims=embed_dims, weights=backbone_weights, small_cnn_channels=tuple(small_cnn_channels),
            in_frames=1 + num_past_frames if temporal_fusion == "early" else 1,
        )
        latent = dict(
            embed_dims=embed_dims,
            queries_per_view=queries_per_view,
            num_heads=num_heads,
            ffn_dims=ffn_dims,
            dropout=dropout,
            depth_bins=depth_bins,
            depth_range=depth_range,
        )
        masks = {"il": il_mask, "rl": rl_mask}
        _check_choice("ego_status", ego_status, tuple(EGO_STATUS))
        _check_choice("motion", motion, MOTIONS)
        if motion != "none" and num_past_frames < 1:
            raise ValueError(f"model.motion={motion!r} compares frames T-1 and T: set model.num_past_frames >= 1 "
                             "(and data.num_past_frames to the same value)")
        self.motion = GroundMotion() if motion == "ground" else None
        motion_dims = self.motion.out_dims if self.motion is not None else 0
        self.actors = nn.ModuleDict(
            {
                n: Actor(
                    embed_dims=embed_dims,
                    n_steps=n_steps,
                    n_modes=n_modes,
                    mask=masks[n],
                    num_heads=num_heads,
                    ffn_dims=ffn_dims,
                    dropout=dropout,
                    sigma_min=sigma_min,
                    sigma_max=sigma_max,
                    latent=latent,
                    stochastic=n == self.rl_name,  # a sigma head only where an RL loss reads it
                    ego_status_dims=EGO_STATUS[ego_status] + motion_dims,
                )
                for n in names
            }
        )
        if rl_init_from_il and {"il", "rl"} <= set(names):
            self.copy_il_into_rl()
        self.temporal = (nn.Linear(embed_dims * (num_past_frames + 1), embed_dims)
                         if num_past_frames > 0 and temporal_fusion == "tokens" else None)
        self.world_model = LatentWorldModel(
            embed_dims=embed_dims, n_steps=n_steps, num_layers=wm_layers, num_heads=num_heads, ffn_dims=ffn_dims, dropout=dropout
        )
        if self.rl_name is not None and rl_method in CRITIC_METHODS:
            self.critic = Critic(embed_dims=embed_dims, num_layers=critic_layers, num_heads=num_heads, ffn_dims=ffn_dims, dropout=dropout)
            self.reference_critic = copy.deepcopy(self.critic).requires_grad_(False)
        else:
            self.critic = None
            self.reference_critic = None

        # PPO-lite samples from the previous iterate of the RL actor (the behaviour policy)
        self.behaviour_actor = (
            copy.deepcopy(self.actors[self.rl_name]).requires_grad_(False)
            if rl_method == "ppo_lite" and self.rl_name is not None
            else None
        )
        # CQL-style offline RL: a Q(s, tau) critic = critic over tokens fused with the trajectory
        self.q_fuse = nn.Linear(embed_dims + 2 * n_steps, embed_dims) if rl_method == "cql" else None
        self.register_buffer("mean_traj_table", torch.zeros(3, n_steps, 2), persistent=True)
        self.metrics = nn.ModuleDict()
        for stage in ("val", "test", "trainslice"):
            for name in [*names, "const_vel", "mean_cmd"]:
                prefix = "train_slice" if stage == "trainslice" else stage
                self.metrics[f"{stage}_{name}"] = PlanningMetrics(
                    protocol=metric_protocol, averaging=metric_averaging, prefix=f"{prefix}/{name}/"
                )
        self._slice_seen = False
        self.skipped_steps = 0
        self._idle_cache: dict[tuple[str, ...], list[nn.Parameter]] = {}  # touch_idle_parameters
        self._figure_sample: dict[str, Any] | None = None
        self._test_records: dict[str, dict[str, Any]] = {}

    # ------------------------------------------------------------------ model
    def encode_frames(self, img: Tensor, img_past: Tensor | None = None, lidar2img: Tensor | None = None) -> dict:
        """The shared encoder, run once per frame and reused by every actor.

        img ``[B, V, 3, H, W]`` (and ``img_past`` ``[B, P, V, 3, H, W]``) -> dict(feats
        ``[B, V, h*w, D]``, hw, img_hw, past ``[B, P, V, h*w, D]`` (token fusion) or None,
        motion ``[B, k]`` of ``model.motion`` from frames T-1 and T and ``lidar2img [B, V, 4, 4]``,
        or None).
        """
        P = self.hparams.num_past_frames
        if P > 0 and (img_past is None or img_past.shape[1] != P):
            got = None if img_past is None else tuple(img_past.shape)
            raise ValueError(f"model.num_past_frames={P} needs batches with 'img_past' of {P} frames, got {got} "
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
                raise ValueError(f"model.motion={self.hparams.motion!r} needs the frame's lidar2img")
            motion = self.motion(img, img_past[:, 0], lidar2img)
        return {"feats": feats, "hw": hw, "img_hw": tuple(img.shape[-2:]), "past": past, "motion": motion}

    def perceive(
        self, actor: str, img: Tensor | None, lidar2img: Tensor, cmd: Tensor, img_past: Tensor | None = None,
        frames: dict | None = None, ego_his: Tensor | None = None,
    ) -> dict:
        """One actor on one frame: latent tokens and plan.

        img ``[B, V, 3, H, W]`` (or ``frames`` from :meth:`encode_frames`), lidar2img
        ``[B, V, 4, 4]``, cmd ``[B, 3]`` -> dict(tokens ``[B, N_t, D]``, mu ``[B, n, 2]``,
        sigma ``[B, n]``, modes, wp, frames). With ``num_past_frames = P`` the frames
        T-1..T-P (``img_past [B, P, V, 3, H, W]``) enter the encoder (early fusion) or are
        fused into the current tokens (token fusion).
        """
        if frames is None:
            frames = self.encode_frames(img, img_past, lidar2img)
        feats, hw, h_w = frames["feats"], frames["hw"], frames["img_hw"]
        tokens = self.actors[actor].encode(feats, hw, lidar2img, h_w)
        if self.temporal is not None:
            past = [self.actors[actor].encode(frames["past"][:, p], hw, lidar2img, h_w)
                    for p in range(self.hparams.num_past_frames)]
            tokens = self.temporal(torch.cat([tokens, *past], dim=-1))
        out = self.actors[actor].plan(tokens, cmd, self.ego_input(frames, ego_his))
        out["tokens"] = tokens
        out["frames"] = frames
        return out

    def ego_status(self, ego_his: Tensor | None) -> Tensor | None:
        """The actors' ego-status input (``model.ego_status``) from ``ego_his [B, 2, 2]``
        (``ego_his_trajs``); None with ``ego_status: none`` (the paper, LAW)."""
        kind = self.hparams.ego_status
        if kind == "none":
            return None
        if ego_his is None:
            raise ValueError(f"model.ego_status={kind!r} needs the batch's ego_his_trajs")
        return ego_status_features(ego_his, kind)

    def ego_input(self, frames: dict, ego_his: Tensor | None) -> Tensor | None:
        """What the actors' ego embedding reads ``[B, k]``: the ego status (``model.ego_status``)
        and the camera motion features (``frames["motion"]``, ``model.motion``), concatenated;
        None when both are off."""
        parts = [x for x in (self.ego_status(ego_his), frames.get("motion")) if x is not None]
        return torch.cat(parts, dim=-1) if parts else None

    def forward(self, batch: dict) -> Tensor:
        """The deployed planner: one actor only. Returns displacements ``[B, n, 2]``."""
        a = self.hparams.deploy_actor
        return self.perceive(a, batch["img"], batch["lidar2img"], batch["ego_fut_cmd"], batch.get("img_past"),
                             ego_his=batch.get("ego_his_trajs"))["mu"]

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

    # ----------------------------------------------------------------- losses
    def perceive_prev(self, batch: dict, names: list[str]) -> dict[str, dict]:
        """Frame T-3 for each actor of ``names``: the encoder runs once, each actor once.

        Uses ``img_prev`` (and ``img_prev_past``), ``lidar2img_prev``, ``ego_fut_cmd_prev``;
        returns ``{name: perceive(...)}`` (tokens ``[B, N_t, D]``, mu ``[B, n, 2]``, ...).
        """
        if not names:
            return {}
        frames = self.encode_frames(batch["img_prev"], batch.get("img_prev_past"), batch["lidar2img_prev"])
        return {n: self.perceive(n, None, batch["lidar2img_prev"], batch["ego_fut_cmd_prev"], frames=frames,
                                 ego_his=batch.get("ego_his_trajs_prev"))
                for n in names}

    def il_losses(self, batch: dict, cur: dict, prev: dict) -> dict[str, Tensor]:
        """L_IL = L_imi + alpha L_wm (paper s.3.1), and with ``prev_frame_loss`` L_imi on frame T-3.

        ``cur`` / ``prev`` are the IL actor's outputs on frames T and T-3. ``imi_prev`` is the
        L1 of the T-3 plan against T-3's own expert future (``ego_fut_trajs_prev``,
        ``ego_fut_masks_prev``), weight 1 like L_imi: the releases' ``prev_frame_loss_waypoint``
        (LAW.py / CoIRL.py ``obtain_history_feat``). It is applied to every sample, as in the
        releases: at a scene start (``has_prev`` False) the dataset repeats frame T as T-3
        (``prepare_train_data`` keeps the current example), so that sample's frame-T loss
        counts twice.
        """
        out = {"imi": L.imitation_l1(cur["mu"], batch["ego_fut_trajs"], batch["ego_fut_masks"]),
               "wm": self.wm_loss(cur, prev)}
        if self.hparams.prev_frame_loss:
            out["imi_prev"] = L.imitation_l1(prev["mu"], batch["ego_fut_trajs_prev"], batch["ego_fut_masks_prev"])
        return out

    def wm_loss(self, cur: dict, prev: dict) -> Tensor:
        """L_wm: WM(s_{T-3}, tau_{T-3}) ~ s_T.detach() at the 1.5 s horizon (paper s.3.1, LAW).

        ``cur`` / ``prev``: one actor's outputs on frames T and T-3. With ``wm_state_grad``
        (LAW) the loss also trains the perception through the tokens s_{T-3}; without it the
        world model reads them detached, so L_wm cannot pull the tokens towards
        sample-independent (trivially predictable) values. tau_{T-3} is never detached
        (REFERENCE s.1).
        """
        state = prev["tokens"] if self.hparams.wm_state_grad else prev["tokens"].detach()
        pred = self.world_model(state, prev["mu"])
        return L.world_model_mse(pred, cur["tokens"].detach())

    def rl_losses(self, batch: dict, cur: dict, prev: dict | None = None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """L_RL = L_act + L_cri + beta L_bc (paper s.3.3) for the RL actor's output ``cur``.

        ``prev`` (the RL actor on frame T-3, given with ``prev_frame_loss``) adds ``bc_prev``,
        L_bc of T-3's policy against T-3's expert (the release's ``prev_frame_loss_rl_bc``,
        weighted beta like L_bc by the caller; every sample, as :meth:`il_losses` explains).
        Returns (losses, diagnostics). Group sampling gives ``K`` groups of
        ``G`` trajectories: K = n (step-aware) or 1 (naive).
        """
        hp = self.hparams
        mu, sigma = cur["mu"], cur["sigma"]
        B, n, _ = mu.shape
        sampler = step_aware_sample if hp.sampling == "step_aware" else naive_sample
        sample = lambda m, s, g: sampler(m, s, g, estimator=hp.pg_estimator)  # noqa: E731
        release = hp.pg_estimator == "release"  # the release z-scores with the unbiased std
        log_prob = LOG_PROBS[hp.pg_estimator]
        if self.behaviour_actor is not None:
            # PPO-lite: roll out the behaviour policy (previous iterate), score under the current one
            feats, hw, h_w = cur["frames"]["feats"], cur["frames"]["hw"], cur["frames"]["img_hw"]
            with torch.no_grad():
                old = self.behaviour_actor.plan(
                    self.behaviour_actor.encode(feats.detach(), hw, batch["lidar2img"], h_w), batch["ego_fut_cmd"],
                    self.ego_input(cur["frames"], batch.get("ego_his_trajs")),
                )
            s = sample(old["mu"], old["sigma"], hp.group_size)
            logp_old = s["logp"].detach()
            logp = gaussian_log_prob(s["actions"], mu[:, None, None], sigma[:, None, None]).sum(-1)
        else:
            s = sample(mu, sigma, hp.group_size)
            logp = s["logp"]
        actions = s["actions"]  # [B, K, G, n, 2]; logp [B, K, G]
        K, G = actions.shape[1], actions.shape[2]
        terms = compute_rewards(actions.reshape(B, K * G, n, 2), batch, self.reward_cfg)
        rewards = terms["reward"].reshape(B, K, G, n)
        returns = rewards.sum(-1)  # [B, K, G]
        state = cur["tokens"].detach()
        diag: dict[str, Tensor] = {
            "reward_mean": returns.mean(),
            "reward_group_spread": returns.std(-1, unbiased=False).mean(),
            **{f"reward_{k}": v.mean() for k, v in terms.items() if k != "reward"},
            **{f"sigma_step{i + 1}": sigma[:, i].mean() for i in range(n)},
        }
        losses: dict[str, Tensor] = {"bc": L.bc_nll(mu, sigma, batch["ego_fut_trajs"], batch["ego_fut_masks"], log_prob)}
        if prev is not None:
            losses["bc_prev"] = L.bc_nll(prev["mu"], prev["sigma"], batch["ego_fut_trajs_prev"],
                                         batch["ego_fut_masks_prev"], log_prob)
        method = hp.rl_method
        if method in ("adcgs", "ppo_lite"):
            v_s = self.critic(state)  # [B]
            with torch.no_grad():
                s_next = self.world_model(state.unsqueeze(1).unsqueeze(1).expand(B, K, G, *state.shape[1:]), actions)
                v_next = self.reference_critic(s_next)  # [B, K, G]
            a = adv_fns.adcgs(returns, v_s.detach(), v_next, hp.gamma, unbiased=release)
            losses["cri"] = hp.critic_weight * L.critic_loss(v_s, a["target"])
            diag.update(v_s=v_s.mean(), v_ref_next=v_next.mean())
            advantage = a["advantage"]
        else:
            advantage = adv_fns.pggs(returns, unbiased=release)["advantage"]
        if method == "ppo_lite":
            losses["act"] = L.ppo_lite_loss(logp, logp_old, advantage, clip=hp.ppo_clip)
        elif method == "cql":
            # Pure offline RL: Q(s, tau) learnt from dataset transitions only (the expert's
            # trajectory and its reward), with the conservative penalty on sampled actions;
            # the actor follows z-scored Q of its samples. No world model.
            q_expert = self.q_value(state, batch["ego_fut_trajs"][:, None])[:, 0]  # [B]
            q_samp = self.q_value(state, actions.flatten(1, 2))  # [B, K*G]
            expert_ret = compute_rewards(batch["ego_fut_trajs"][:, None], batch, self.reward_cfg)["reward"].sum(-1)[:, 0]
            losses["cri"] = hp.critic_weight * (
                (q_expert - expert_ret).pow(2).mean() + L.cql_penalty(q_expert, q_samp, hp.cql_alpha)
            )
            advantage = adv_fns.group_zscore(q_samp.detach().reshape(B, K, G), unbiased=release)
            losses["act"] = L.actor_loss(logp, advantage)
            diag.update(v_s=q_expert.mean())
        else:
            losses["act"] = L.actor_loss(logp, advantage)
        diag["advantage_abs"] = advantage.abs().mean()
        return losses, diag

    def q_value(self, state: Tensor, traj: Tensor) -> Tensor:
        """Q(s, tau) of the CQL ablation: state ``[B, N_t, D]``, traj ``[B, M, n, 2]`` -> ``[B, M]``."""
        B, M = traj.shape[:2]
        tok = state[:, None].expand(B, M, *state.shape[1:])
        flat = traj.flatten(2)[:, :, None, :].expand(B, M, state.shape[1], traj.shape[2] * 2)
        return self.critic(self.q_fuse(torch.cat([tok, flat], dim=-1)))

    def active_losses(self, step: int) -> tuple[bool, bool]:
        """(IL active, RL active) at iteration ``step`` for the strategy."""
        st = self.hparams.strategy
        if st == "pure_il":
            return True, False
        if st == "pure_rl":
            return False, True
        if st == "interval":
            return step % 2 == 0, step % 2 == 1
        if st == "two_stage":
            return step < self.hparams.rl_start_step, step >= self.hparams.rl_start_step
        return True, step >= self.hparams.rl_start_step

    # --------------------------------------------------------------- training
    def wm_owner(self, il_on: bool) -> str | None:
        """The actor whose T-3 tokens and plan train the world model this step, or None (no L_wm):
        the IL actor while L_IL is on; otherwise the world model keeps learning for imagination
        in pure RL and in the two-stage RL stage (the one actor), and rests in interval RL steps."""
        if il_on and self.il_name is not None:
            return self.il_name
        if self.il_name is None or self.hparams.strategy == "two_stage":
            return self.il_name or self.rl_name
        return None

    def compute_losses(self, batch: dict, step: int) -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, dict]]:
        """The active, weighted losses of iteration ``step``: (parts, diagnostics, actor outputs on frame T).

        Parts: ``imi``, ``wm``, ``imi_prev`` (IL side), ``act``, ``cri``, ``bc``, ``bc_prev`` (RL
        side); the ``*_prev`` terms with ``prev_frame_loss``. Frame T-3 is encoded once and run
        through each actor that a T-3 term reads.
        """
        hp = self.hparams
        il_on, rl_on = self.active_losses(step)
        il_on, rl_on = il_on and self.il_name is not None, rl_on and self.rl_name is not None
        frames = self.encode_frames(batch["img"], batch.get("img_past"), batch["lidar2img"])  # shared by the actors
        outs = {name: self.perceive(name, None, batch["lidar2img"], batch["ego_fut_cmd"], frames=frames,
                                    ego_his=batch.get("ego_his_trajs"))
                for name in self.actors}
        wm_owner = self.wm_owner(il_on)
        rl_prev = self.rl_name if rl_on and hp.prev_frame_loss else None
        prev = self.perceive_prev(batch, sorted({n for n in (wm_owner, rl_prev) if n is not None}))
        parts: dict[str, Tensor] = {}
        diag: dict[str, Tensor] = {}
        if il_on:
            il = self.il_losses(batch, outs[self.il_name], prev[self.il_name])
            parts["imi"] = il["imi"]
            parts["wm"] = hp.alpha * il["wm"]
            if "imi_prev" in il:
                parts["imi_prev"] = il["imi_prev"]
        elif wm_owner is not None:
            parts["wm"] = hp.alpha * self.wm_loss(outs[wm_owner], prev[wm_owner])
        if rl_on:
            rl, diag = self.rl_losses(batch, outs[self.rl_name], prev.get(rl_prev) if rl_prev else None)
            parts["act"] = hp.rl_weight * rl["act"]
            parts["cri"] = rl.get("cri", torch.zeros((), device=self.device))
            parts["bc"] = hp.rl_weight * hp.beta * rl["bc"]
            if "bc_prev" in rl:
                parts["bc_prev"] = hp.rl_weight * hp.beta * rl["bc_prev"]
        return parts, diag, outs

    def touch_idle_parameters(self, total: Tensor, kind: tuple[str, ...] | None = None) -> tuple[Tensor, list[nn.Parameter]]:
        """Make every trainable parameter take part in the backward of ``total`` (plain DDP).

        The parameters that ``total``'s autograd graph does not reach (a strategy's idle side
        this step, e.g. the world model in an interval RL step) get a zero-weighted term,
        ``total + 0 * sum_p p.sum()``, so DDP without ``find_unused_parameters`` sees them all.
        Returns (the new total, the idle parameters): the caller sets their ``grad`` back to
        None after the backward, so AdamW skips them exactly as in a single process.
        ``kind`` (the names of the step's loss parts) caches the graph walk: the same parts
        build the same graph (the walk costs tens of ms).
        """
        idle = self._idle_cache.get(kind) if kind is not None else None
        if idle is None:
            reached = _reached_leaves(total)
            idle = [p for p in self.parameters() if p.requires_grad and id(p) not in reached]
            if kind is not None:
                self._idle_cache[kind] = idle
        if idle:
            total = total + 0.0 * torch.stack([p.sum() for p in idle]).sum()
        return total, idle

    def training_step(self, batch: dict, batch_idx: int) -> dict:
        hp = self.hparams
        step = self.global_step
        parts, diag, outs = self.compute_losses(batch, step)
        total = sum(parts.values())
        idle: list[nn.Parameter] = []
        if self.trainer.world_size > 1:
            total, idle = self.touch_idle_parameters(total, kind=tuple(sorted(parts)))

        finite = torch.isfinite(total.detach())
        bad = self.trainer.strategy.reduce_boolean_decision(not bool(finite), all=False)
        optimizers = self.optimizers()
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        if bad:
            if hp.nan_policy == "raise":
                vals = ", ".join(f"{k}={v.item():.4g}" for k, v in parts.items())
                raise FloatingPointError(f"non-finite training loss at step {step}: {vals} (set model.nan_policy=skip to skip such steps)")
            self.skipped_steps += 1
        else:
            self.manual_backward(total)
            for p in idle:
                p.grad = None  # zero-weighted DDP touch only: not a step of these parameters
            for opt in optimizers:
                if hp.grad_clip:
                    self.clip_gradients(opt, gradient_clip_val=hp.grad_clip, gradient_clip_algorithm="norm")
            # The first optimiser goes through Lightning (it counts global_step); the
            # others step their torch optimiser directly, so that global_step counts
            # training iterations, not optimiser steps (REFERENCE s.5).
            optimizers[0].step()
            for opt in optimizers[1:]:
                opt.optimizer.step()
        if self.behaviour_actor is not None and self.rl_name is not None:
            self.behaviour_actor.set_mask(self.actors[self.rl_name].mask)  # first: it builds or drops the attention
            self.behaviour_actor.load_state_dict(self.actors[self.rl_name].state_dict())
        if bad:
            optimizers[0].step()  # all grads are None: a no-op that still advances global_step
        schedulers = self.lr_schedulers()
        schedulers = schedulers if isinstance(schedulers, list) else [schedulers] if schedulers is not None else []
        for sch in schedulers:
            sch.step()

        bs = batch["img"].shape[0]
        self.log("train/loss", total.detach(), prog_bar=True, batch_size=bs)
        for k, v in parts.items():
            self.log(f"train/loss_{k}", v.detach(), batch_size=bs)
        for k, v in diag.items():
            self.log(f"train/rl/{k}", v.detach(), batch_size=bs)
        for n, o in outs.items():
            # representation-collapse watch: std of the latent tokens across the batch
            # (LayerNorm scale 1); near 0 means the tokens no longer depend on the image
            if bs > 1:
                self.log(f"train/{n}/token_std", o["tokens"].detach().std(dim=0).mean(), batch_size=bs)
        self.log("train/skipped_nonfinite", float(self.skipped_steps), batch_size=bs)
        for i, opt in enumerate(optimizers):
            self.log(f"lr/opt{i}", opt.param_groups[-1]["lr"], batch_size=bs)

        return {
            "loss": total.detach(),
            "plans": {n: o["mu"].detach() for n, o in outs.items()},
            "sigma": {n: o["sigma"].detach() for n, o in outs.items() if "sigma" in o},
            "diag": {k: v.detach() for k, v in diag.items()},
        }

    # ------------------------------------------------------------ evaluation
    def actor_plans(self, batch: dict) -> dict[str, Tensor]:
        """Every actor's mean plan ``[B, n, 2]`` on frame T, the encoder run once."""
        frames = self.encode_frames(batch["img"], batch.get("img_past"), batch["lidar2img"])
        return {name: self.perceive(name, None, batch["lidar2img"], batch["ego_fut_cmd"], frames=frames,
                                    ego_his=batch.get("ego_his_trajs"))["mu"]
                for name in self.actors}

    def _eval_step(self, stage: str, batch: dict, batch_idx: int) -> tuple[dict[str, Tensor], dict[str, dict]]:
        """Plans of every actor and baseline, ``[B, n, 2]`` each, and their per-sample errors
        (computed once: the raster protocol is the costly part of evaluation)."""
        plans = self.actor_plans(batch)
        plans["const_vel"] = constant_velocity(batch["ego_his_trajs"], self.hparams.n_steps)
        plans["mean_cmd"] = mean_per_command(batch["ego_fut_cmd"], self.mean_traj_table)
        errors = {name: planning_errors(p, batch, protocol=self.metric_protocol) for name, p in plans.items()}
        for name, p in plans.items():
            self.metrics[f"{stage}_{name}"].update(p, batch, errors=errors[name])
        return plans, errors

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        """Validation (loader 0) and, with ``--data.train_slice_scenes``, the fixed slice of the
        training split (loader 1, logged as ``train_slice/...``): the two curves side by side
        tell over- from under-fitting."""
        if dataloader_idx == 1:
            self._eval_step("trainslice", batch, batch_idx)
            self._slice_seen = True
            return
        plans, _ = self._eval_step("val", batch, batch_idx)
        if batch_idx == 0 and self.log_figures:
            self._figure_sample = {"batch": {k: (v[:1].cpu() if torch.is_tensor(v) else v[:1]) for k, v in batch.items()},
                                   "plans": {k: v[:1].cpu() for k, v in plans.items()}}

    def test_step(self, batch: dict, batch_idx: int) -> None:
        plans, errors = self._eval_step("test", batch, batch_idx)
        for name, p in plans.items():
            err = errors[name]
            rec = self._test_records.setdefault(name, {})
            pos = p.cumsum(1).cpu()
            for i, tok in enumerate(batch["token"]):
                rec[tok] = {
                    "plan": pos[i].tolist(),
                    "l2": err["l2"][i].cpu().tolist(),
                    "col": [int(c) for c in err["col"][i].cpu().tolist()],
                    "fut_valid": bool(batch["fut_valid_flag"][i]),
                }

    def _log_metrics(self, stage: str) -> dict[str, dict[str, float]]:
        table: dict[str, dict[str, float]] = {}
        for key, metric in self.metrics.items():
            if not key.startswith(stage + "_"):
                continue
            name = key[len(stage) + 1 :]
            values = metric.compute()
            count_keys = [k for k in values if k.endswith("count")]
            count = values.pop(count_keys[0]) if count_keys else None
            self.log_dict({k: v for k, v in values.items()}, sync_dist=False)
            table[name] = {k.rsplit("/", 1)[-1]: float(v) for k, v in values.items()}
            if count is not None:
                table[name]["count"] = float(count)
            metric.reset()
        return table

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")
        if self._slice_seen:
            self._log_metrics("trainslice")
            self._slice_seen = False
        if self._figure_sample is not None and self.logger is not None and hasattr(self.logger.experiment, "add_figure"):
            import matplotlib.pyplot as plt

            from coirl.viz import bev_figure

            fig = bev_figure(self._figure_sample["batch"], self._figure_sample["plans"], index=0)
            self.logger.experiment.add_figure("val/bev", fig, global_step=self.global_step)
            plt.close(fig)  # loggers without a real add_figure (fast_dev_run's dummy) leave it open
        self._figure_sample = None

    def on_test_epoch_start(self) -> None:
        self._test_records = {}

    def on_test_epoch_end(self) -> None:
        from coirl.report import format_table, write_test_json

        table = self._log_metrics("test")
        records = self._test_records
        if self.trainer.world_size > 1 and torch.distributed.is_initialized():
            gathered: list = [None] * self.trainer.world_size
            torch.distributed.all_gather_object(gathered, records)
            records = {}
            for part in gathered:
                for name, rec in part.items():
                    records.setdefault(name, {}).update(rec)
        log_dir = self.trainer.log_dir  # a collective under DDP: every rank must ask
        if self.trainer.is_global_zero:
            print(format_table(table, deploy=self.hparams.deploy_actor))
            path = self.test_output
            if path is None:
                path = os.path.join(log_dir or self.trainer.default_root_dir, "test_results.json")
            write_test_json(path, table, records, model=self.hparams.strategy, hparams=dict(self.hparams))
            print(f"test results written to {path}")
        self.test_table = table

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        mu = self(batch)
        return {"token": batch["token"], "plan": mu.cumsum(1)}

    # -------------------------------------------------------------- set-up
    def setup(self, stage: str) -> None:
        # AdamW's second moments of small gradients become subnormal floats, which
        # make CPU arithmetic ~20x slower (measured: a demo step 4.3 s -> 0.23 s).
        torch.set_flush_denormal(True)

    def on_fit_start(self) -> None:
        self._idle_cache = {}  # callbacks' setup may have built or dropped parameters (CausalMask)
        self._load_mean_table()

    def on_validation_start(self) -> None:
        self._load_mean_table()

    def on_test_start(self) -> None:
        self._load_mean_table()

    def _load_mean_table(self) -> None:
        """Fill ``mean_traj_table [3, n, 2]`` from the datamodule's training split (once; a
        checkpoint restores it) and, with ``plan_anchor="mean"``, every actor's ``anchor``."""
        dm = getattr(self.trainer, "datamodule", None)
        if dm is not None and hasattr(dm, "mean_trajectory_per_command") and not bool(self.mean_traj_table.any()):
            self.mean_traj_table.copy_(dm.mean_trajectory_per_command().to(self.mean_traj_table))
            if self.hparams.plan_anchor == "mean":
                self.set_plan_anchor(self.mean_traj_table)

    def set_plan_anchor(self, table: Tensor) -> None:
        """Copy ``table [3, n, 2]`` (displacements per command) into every actor's ``anchor``."""
        actors = [*self.actors.values()] + ([self.behaviour_actor] if self.behaviour_actor is not None else [])
        for actor in actors:
            actor.anchor.copy_(table)

    def configure_optimizers(self):
        hp = self.hparams
        backbone = list(self.encoder.backbone_parameters())
        bb_ids = {id(p) for p in backbone}
        encoder_rest = [p for p in self.encoder.parameters() if id(p) not in bb_ids]
        il_side: list[nn.Parameter] = [*encoder_rest, *self.world_model.parameters()]
        if self.temporal is not None:
            il_side += list(self.temporal.parameters())
        rl_side: list[nn.Parameter] = []
        if self.il_name is not None:
            il_side += list(self.actors[self.il_name].parameters())
        if self.rl_name is not None and self.rl_name != self.il_name:
            rl_side += list(self.actors[self.rl_name].parameters())
        if self.critic is not None:
            rl_side += list(self.critic.parameters())
        if self.q_fuse is not None:
            rl_side += list(self.q_fuse.parameters())
        rl_lr = hp.rl_lr if hp.rl_lr is not None else hp.lr
        groups = [{"params": backbone, "lr": hp.lr * hp.backbone_lr_mult}, {"params": il_side, "lr": hp.lr}]
        # foreach: one multi-tensor update per group, not one per parameter (CPU defaults to the
        # per-parameter loop; measured on the demo step: optimiser 0.091 -> 0.061 s)
        opts = [torch.optim.AdamW(groups, lr=hp.lr, weight_decay=hp.weight_decay, foreach=True)]
        if rl_side:
            opts.append(torch.optim.AdamW(rl_side, lr=rl_lr, weight_decay=hp.weight_decay, foreach=True))
        total = self._total_steps()
        fn = lambda step: warmup_cosine(step, total, hp.warmup_steps, hp.warmup_ratio, hp.min_lr_ratio)  # noqa: E731
        scheds = [{"scheduler": torch.optim.lr_scheduler.LambdaLR(o, fn), "interval": "step"} for o in opts]
        return opts, scheds

    def _total_steps(self) -> int:
        try:
            total = self.trainer.estimated_stepping_batches
        except Exception:  # noqa: BLE001 - no trainer attached (unit use)
            total = float("inf")
        if not math.isfinite(total):
            return max(1, self.hparams.warmup_steps * 2)
        return int(total)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["coirl_skipped_steps"] = self.skipped_steps
        # group sampling draws from the global RNG: keep it so a resumed run continues exactly
        name, keys, pos, has_gauss, cached = np.random.get_state()
        checkpoint["coirl_rng"] = {  # plain types only: checkpoints load with weights_only=True
            "torch": torch.get_rng_state(),
            "random": random.getstate(),
            "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.skipped_steps = int(checkpoint.get("coirl_skipped_steps", 0))
        rng = checkpoint.get("coirl_rng")
        if rng is not None:
            torch.set_rng_state(rng["torch"])
            random.setstate(rng["random"])
            name, keys, pos, has_gauss, cached = rng["numpy"]
            np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
