"""CoIRLModule: the Lightning wiring of CoIRL-AD (and of LAW with ``strategy: pure_il``).

It holds a :class:`~coirl.model.planner.Planner` (shared encoder + IL and/or RL actor), the
latent world model, the critic and its EMA copy, and a :class:`~coirl.strategy.Strategy` row;
the losses are :func:`coirl.objective.training_objective`'s; this module owns the optimisers,
the schedules, one backward per iteration, evaluation and the checkpoint format.

Callbacks touch it through a small named surface: ``planner`` (``planner.actors["il"]``,
``planner.plan_batch``), ``actors`` (the planner's), ``critic``, ``reference_critic``,
``world_model``, ``strategy``, ``reward_cfg``, and the dict :meth:`training_step` returns
(``plans``, ``sigma``, ``diag``). The RNG state and the test report are callbacks the module
brings itself (:meth:`configure_callbacks`).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor, nn

from coirl.baselines import constant_velocity, mean_per_command
from coirl.config import UserError, check_choice
from coirl.ddp import IdleParameters
from coirl.metrics import PlanningMetrics, planning_errors
from coirl.model import Critic, LatentWorldModel
from coirl.model.planner import Planner
from coirl.objective import CRITIC_METHODS, RL_METHODS, SAMPLERS, Nets, training_objective
from coirl.rewards import RewardConfig
from coirl.rl.losses import IMITATION_NORMS
from coirl.rl.sampling import ESTIMATORS
from coirl.schedule import warmup_cosine
from coirl.strategy import get_strategy

NAN_POLICIES = ("raise", "skip")
PGGS_FORMS = ("paper", "release")
OPTIMIZER_LAYOUTS = ("per_side", "single")  # the strategy's IL and RL sides, or one AdamW (the release)
PLAN_ANCHORS = ("none", "mean")
# Before the Planner existed the module held these directly: checkpoints of then name them so.
PLANNER_KEYS = ("encoder.", "actors.", "temporal.", "motion.")


class CoIRLModule(pl.LightningModule):
    """CoIRL-AD as a LightningModule; every argument is a ``model.<name>`` config option."""

    def __init__(
        self,
        # perception (LAW: Swin-T last stage, D = 256, 6 views x 6 queries, 64 PETR depth bins)
        backbone: str = "swin_t", backbone_weights: str | None = None,
        small_cnn_channels: tuple[int, ...] = (16, 32, 64, 128), embed_dims: int = 256, num_heads: int = 8,
        ffn_dims: int = 1024, dropout: float = 0.1, queries_per_view: int = 6, depth_bins: int = 64,
        depth_range: float = 61.2, wm_layers: int = 2, wm_residual: bool = False, critic_layers: int = 2,
        num_past_frames: int = 0, temporal_fusion: str = "early", perception: str = "cameras",
        # the releases' architecture details (configs/pieces/model_paper.yaml sets them; docs/fidelity.md)
        query_decoder: str = "detr", depth_start: float = 1.0, backbone_dropout: float = 0.0,
        backbone_drop_path: float = 0.2, imitation_norm: str = "valid",
        # planning (paper s.3.1-3.3): masks, sigma bounds, inputs
        n_steps: int = 6, n_modes: int = 3, il_mask: str = "none", rl_mask: str = "inverse",
        sigma_min: float = 0.2, sigma_max: float = 5.0, sigma_bound: str = "clamp", plan_anchor: str = "none",
        prev_frame_loss: bool = True,
        ego_status: str = "none", motion: str = "none",
        # integration and RL (paper s.3.3-3.4, appendix)
        strategy: str = "decoupled", rl_start_step: int = 0, rl_init_from_il: bool = False,
        rl_method: str = "adcgs", sampling: str = "step_aware", pg_estimator: str = "score_function",
        group_size: int = 32, alpha: float = 0.2, wm_state_grad: bool = True, wm_on_rl: bool = False,
        critic_on_imagined: bool = False, gamma: float = 0.5, imagination_horizon: int = 1, policy_gradient: bool = True,
        beta: float = 0.005, rl_weight: float = 1.0, critic_weight: float = 1.0, ppo_clip: float = 0.2,
        cql_alpha: float = 1.0, reward: RewardConfig = RewardConfig(), pggs_form: str = "paper",
        # optimisation (LAW: AdamW 5e-5, backbone x0.1, 500 warm-up iterations, cosine, clip 35)
        lr: float = 5e-5, rl_lr: float | None = None, weight_decay: float = 0.01, backbone_lr_mult: float = 0.1,
        optimizer: str = "per_side",
        warmup_steps: int = 500, warmup_ratio: float = 1.0 / 3.0, min_lr_ratio: float = 1e-3,
        grad_clip: float | None = 35.0, nan_policy: str = "raise",
        # evaluation (not hyperparameters: a checkpoint's values must not override them at test time)
        deploy_actor: str = "il", metric_protocol: str = "raster", metric_averaging: str = "stp3",
        test_output: str | None = None, log_figures: bool = True,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["metric_protocol", "metric_averaging", "test_output", "log_figures"])
        self.metric_protocol, self.metric_averaging = metric_protocol, metric_averaging
        self.test_output, self.log_figures = test_output, log_figures
        self.automatic_optimization = False
        self.strategy = get_strategy(strategy)
        self._check_options()
        try:  # a RewardConfig from the CLI (its keys merge across config files), a dict from a checkpoint
            self.reward_cfg = reward if isinstance(reward, RewardConfig) else RewardConfig(**(reward or {}))
        except TypeError as err:
            raise UserError(f"model.reward: {err}") from None
        self.hparams["reward"] = dataclasses.asdict(self.reward_cfg)  # plain data in checkpoints
        st = self.strategy
        self.planner = Planner(
            actors={n: {"il": il_mask, "rl": rl_mask}[n] for n in st.actors}, stochastic=[st.rl] if st.rl else [],
            deploy=deploy_actor, backbone=backbone, backbone_weights=backbone_weights,
            small_cnn_channels=small_cnn_channels, embed_dims=embed_dims, num_heads=num_heads, ffn_dims=ffn_dims,
            dropout=dropout, queries_per_view=queries_per_view, depth_bins=depth_bins, depth_range=depth_range,
            depth_start=depth_start, decoder=query_decoder, backbone_dropout=backbone_dropout,
            backbone_drop_path=backbone_drop_path,
            num_past_frames=num_past_frames, temporal_fusion=temporal_fusion, n_steps=n_steps, n_modes=n_modes,
            sigma_min=sigma_min, sigma_max=sigma_max, sigma_bound=sigma_bound, ego_status=ego_status, motion=motion,
            perception=perception)
        if rl_init_from_il and {"il", "rl"} <= set(st.actors):
            self.planner.copy_il_into_rl()
        self._build_rl_nets()
        self.register_buffer("mean_traj_table", torch.zeros(3, n_steps, 2), persistent=True)
        self.metrics = nn.ModuleDict({
            f"{stage}_{name}": PlanningMetrics(protocol=metric_protocol, averaging=metric_averaging,
                                               prefix=f"{'train_slice' if stage == 'trainslice' else stage}/{name}/")
            for stage in ("val", "test", "trainslice") for name in [*st.actors, "const_vel", "mean_cmd"]})
        self.skipped_steps = 0
        self.idle = IdleParameters()  # plain-DDP touch of the parameters an iteration does not train
        self.test_table: dict[str, dict[str, float]] = {}
        self._slice_seen = False
        self._figure_sample: dict[str, Any] | None = None

    def _check_options(self) -> None:
        """One-line errors for option values that no part checks itself."""
        hp = self.hparams
        check_choice("model.rl_method", hp.rl_method, tuple(RL_METHODS))
        check_choice("model.sampling", hp.sampling, tuple(SAMPLERS))
        check_choice("model.nan_policy", hp.nan_policy, NAN_POLICIES)
        check_choice("model.plan_anchor", hp.plan_anchor, PLAN_ANCHORS)
        check_choice("model.pg_estimator", hp.pg_estimator, ESTIMATORS)
        check_choice("model.imitation_norm", hp.imitation_norm, IMITATION_NORMS)
        check_choice("model.pggs_form", hp.pggs_form, PGGS_FORMS)
        check_choice("model.optimizer", hp.optimizer, OPTIMIZER_LAYOUTS)
        if hp.optimizer == "single" and hp.rl_lr is not None:
            raise UserError("model.rl_lr needs model.optimizer per_side (one optimiser has one learning rate)")
        if hp.pggs_form == "release" and hp.sampling != "step_aware":
            raise UserError("model.pggs_form='release' truncates group i at step i: it needs model.sampling step_aware")
        if hp.pg_estimator == "release" and hp.rl_method == "ppo_lite":
            raise UserError("model.pg_estimator='release' takes log pi at reparameterised samples of the current "
                            "policy; model.rl_method='ppo_lite' samples the behaviour policy: use pg_estimator "
                            "score_function with it")
        if hp.pg_estimator == "release" and hp.group_size < 2:
            raise UserError(f"model.pg_estimator='release' z-scores with the unbiased std: model.group_size must be "
                            f">= 2, got {hp.group_size}")
        if hp.rl_method == "ppo_lite" and self.strategy.rl is not None and hp.perception != "cameras":
            raise UserError(f"model.rl_method='ppo_lite' re-encodes the camera features with its behaviour actor: "
                            f"it needs model.perception cameras, got {hp.perception!r}")
        if hp.plan_anchor == "mean" and hp.n_modes != 3:
            raise UserError(f"model.plan_anchor='mean' needs n_modes=3 (one mean trajectory per command), got {hp.n_modes}")

    def _build_rl_nets(self) -> None:
        """World model (always: L_wm is part of L_IL), and what the RL method reads: the critic and
        its EMA copy, PPO-lite's behaviour actor, CQL's Q fusion. Built only where a loss reads
        them (plain DDP: every built parameter takes part in the backward)."""
        hp, rl = self.hparams, self.strategy.rl
        self.world_model = LatentWorldModel(embed_dims=hp.embed_dims, n_steps=hp.n_steps, num_layers=hp.wm_layers,
                                            num_heads=hp.num_heads, ffn_dims=hp.ffn_dims, dropout=hp.dropout,
                                            residual=hp.wm_residual)
        self.critic = self.reference_critic = None
        if rl is not None and hp.rl_method in CRITIC_METHODS:
            self.critic = Critic(embed_dims=hp.embed_dims, num_layers=hp.critic_layers, num_heads=hp.num_heads,
                                 ffn_dims=hp.ffn_dims, dropout=hp.dropout,
                                 query_std=1.0 if hp.query_decoder == "release" else 0.02)
            self.reference_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.behaviour_actor = (copy.deepcopy(self.planner.actors[rl]).requires_grad_(False)
                                if hp.rl_method == "ppo_lite" and rl is not None else None)
        self.q_fuse = nn.Linear(hp.embed_dims + 2 * hp.n_steps, hp.embed_dims) if hp.rl_method == "cql" else None

    # ------------------------------------------------------------------ surface
    @property
    def actors(self) -> nn.ModuleDict:
        """The planner's actors, ``{"il": Actor, "rl": Actor}`` (those the strategy has)."""
        return self.planner.actors

    @property
    def nets(self) -> Nets:
        return Nets(self.world_model, self.critic, self.reference_critic, self.q_fuse, self.behaviour_actor)

    def forward(self, batch: dict) -> Tensor:
        """The deployed planner on a schema batch: displacements ``[B, n, 2]``."""
        return self.planner(*self.planner.batch_inputs(batch))

    def configure_callbacks(self) -> list[pl.Callback]:
        """What every run of this module needs: the RNG state in checkpoints, the test report
        (those the trainer does not have yet: ``test_after_fit`` reuses fit's)."""
        from coirl.callbacks.rng_state import RNGState
        from coirl.callbacks.test_report import TestReport

        have = {type(c) for c in self.trainer.callbacks}
        return [c for c in (RNGState(), TestReport(self.test_output)) if type(c) not in have]

    # ----------------------------------------------------------------- training
    def losses(self, batch: dict, step: int) -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, dict]]:
        """The weighted loss parts of iteration ``step`` on ``batch``, the diagnostics and the actors'
        outputs on frame T (:func:`coirl.objective.training_objective`)."""
        return training_objective(self.planner, self.nets, self.strategy, self.planner.objective_batch(batch), step,
                                  self.reward_cfg, self.hparams)

    def training_step(self, batch: dict, batch_idx: int) -> dict:
        parts, diag, outs = self.losses(batch, self.global_step)
        total = sum(parts.values())
        idle: list[nn.Parameter] = []
        if self.trainer.world_size > 1:
            total, idle = self.idle.touch(self, total, kind=tuple(sorted(parts)))
        optimizers = self._optimizers()
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        bad = self.trainer.strategy.reduce_boolean_decision(not bool(torch.isfinite(total.detach())), all=False)
        if bad:
            self._nonfinite(parts)
        else:
            self.manual_backward(total)
            for p in idle:
                p.grad = None  # zero-weighted DDP touch only: not a step of these parameters
            self._step(optimizers)
        if self.behaviour_actor is not None:
            self.behaviour_actor.set_mask(self.actors[self.strategy.rl].mask)  # first: it builds or drops the attention
            self.behaviour_actor.load_state_dict(self.actors[self.strategy.rl].state_dict())
        if bad:
            optimizers[0].step()  # all grads are None: a no-op that still advances global_step
        for sch in self._schedulers():
            sch.step()
        self._log_step(batch, total, parts, diag, outs, optimizers)
        return {
            "loss": total.detach(),
            "plans": {n: o["mu"].detach() for n, o in outs.items()},
            "sigma": {n: o["sigma"].detach() for n, o in outs.items() if "sigma" in o},
            "diag": {k: v.detach() for k, v in diag.items()},
        }

    def _optimizers(self) -> list:
        opts = self.optimizers()
        return opts if isinstance(opts, list) else [opts]

    def _schedulers(self) -> list:
        s = self.lr_schedulers()
        return s if isinstance(s, list) else [s] if s is not None else []

    def _nonfinite(self, parts: dict[str, Tensor]) -> None:
        """A non-finite total loss: raise (``nan_policy: raise``, naming every part) or count a skip."""
        if self.hparams.nan_policy == "raise":
            vals = ", ".join(f"{k}={v.item():.4g}" for k, v in parts.items())
            raise FloatingPointError(f"non-finite training loss at step {self.global_step}: {vals} "
                                     "(set model.nan_policy=skip to skip such steps)")
        self.skipped_steps += 1

    def _step(self, optimizers: list) -> None:
        """Clip each optimiser's gradients (``grad_clip``, norm), then step them. The first goes
        through Lightning (it counts ``global_step``); the others step their torch optimiser
        directly, so that ``global_step`` counts training iterations, not optimiser steps."""
        for opt in optimizers:
            if self.hparams.grad_clip:
                self.clip_gradients(opt, gradient_clip_val=self.hparams.grad_clip, gradient_clip_algorithm="norm")
        optimizers[0].step()
        for opt in optimizers[1:]:
            opt.optimizer.step()

    def _log_step(self, batch: dict, total: Tensor, parts: dict, diag: dict, outs: dict, optimizers: list) -> None:
        bs = batch["ego_fut_cmd"].shape[0]
        self.log("train/loss", total.detach(), prog_bar=True, batch_size=bs)
        for k, v in parts.items():
            self.log(f"train/loss_{k}", v.detach(), batch_size=bs)
        for k, v in diag.items():
            self.log(f"train/rl/{k}", v.detach(), batch_size=bs)
        if bs > 1:  # representation-collapse watch: token std across the batch (near 0: image-blind tokens)
            for n, o in outs.items():
                self.log(f"train/{n}/token_std", o["tokens"].detach().std(dim=0).mean(), batch_size=bs)
        self.log("train/skipped_nonfinite", float(self.skipped_steps), batch_size=bs)
        for i, opt in enumerate(optimizers):
            self.log(f"lr/opt{i}", opt.param_groups[-1]["lr"], batch_size=bs)

    # --------------------------------------------------------------- evaluation
    def _eval_step(self, stage: str, batch: dict) -> tuple[dict[str, Tensor], dict[str, dict]]:
        """Plans of every actor and baseline, ``[B, n, 2]`` each, and their per-sample errors
        (computed once: the raster protocol is the costly part of evaluation)."""
        plans = self.planner.plan_batch(batch)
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
            self._eval_step("trainslice", batch)
            self._slice_seen = True
            return
        plans, _ = self._eval_step("val", batch)
        if batch_idx == 0 and self.log_figures:
            self._figure_sample = {"batch": {k: (v[:1].cpu() if torch.is_tensor(v) else v[:1]) for k, v in batch.items()},
                                   "plans": {k: v[:1].cpu() for k, v in plans.items()}}

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        """Plans and per-sample errors of every actor and baseline, for the TestReport callback."""
        plans, errors = self._eval_step("test", batch)
        return {"plans": plans, "errors": errors}

    def _log_metrics(self, stage: str) -> dict[str, dict[str, float]]:
        table: dict[str, dict[str, float]] = {}
        for key, metric in self.metrics.items():
            if not key.startswith(stage + "_"):
                continue
            values = metric.compute()
            count_keys = [k for k in values if k.endswith("count")]
            count = values.pop(count_keys[0]) if count_keys else None
            self.log_dict(dict(values), sync_dist=False)
            row = table[key[len(stage) + 1:]] = {k.rsplit("/", 1)[-1]: float(v) for k, v in values.items()}
            if count is not None:
                row["count"] = float(count)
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

    def on_test_epoch_end(self) -> None:
        self.test_table = self._log_metrics("test")  # printed and written by the TestReport callback

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        return {"token": batch["token"], "plan": self(batch).cumsum(1)}

    # ------------------------------------------------------------------- set-up
    def setup(self, stage: str) -> None:
        # AdamW's second moments of small gradients become subnormal floats, which
        # make CPU arithmetic ~20x slower (measured: a demo step 4.3 s -> 0.23 s).
        torch.set_flush_denormal(True)

    def on_fit_start(self) -> None:
        self.idle.reset()  # callbacks' setup may have built or dropped parameters (CausalMask)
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
        for actor in [*self.actors.values(), *([self.behaviour_actor] if self.behaviour_actor is not None else [])]:
            actor.anchor.copy_(table)

    def _param_parts(self) -> dict[str, list[nn.Parameter]]:
        """The parameters of each part an optimiser of :attr:`Strategy.optimizers` names."""
        st = self.strategy
        backbone = list(self.planner.encoder.backbone_parameters())
        ids = {id(p) for p in backbone}
        params = lambda m: list(m.parameters()) if m is not None else []  # noqa: E731
        return {
            "backbone": backbone,
            "encoder": [p for p in self.planner.encoder.parameters() if id(p) not in ids],
            "world_model": params(self.world_model), "temporal": params(self.planner.temporal),
            "il_actor": params(self.actors[st.il]) if st.il else [],
            "rl_actor": params(self.actors[st.rl]) if st.rl and st.rl != st.il else [],
            "critic": params(self.critic), "q_fuse": params(self.q_fuse),
        }

    def configure_optimizers(self):
        """One AdamW per side of :attr:`Strategy.optimizers` (``lr`` for the IL side, ``rl_lr`` for
        the RL side), or with ``optimizer: single`` one AdamW over every part (the release: one
        gradient clip over all parameters); the backbone in its own group at ``lr x
        backbone_lr_mult``; warm-up + cosine."""
        hp = self.hparams
        parts = self._param_parts()
        layout = self.strategy.optimizers
        if hp.optimizer == "single":
            layout = (("il", tuple(n for _, names in layout for n in names)),)
        opts = []
        for side, names in layout:
            lr = hp.lr if side == "il" or hp.rl_lr is None else hp.rl_lr
            rest = [p for n in names if n != "backbone" for p in parts[n]]
            groups = ([{"params": parts["backbone"], "lr": hp.lr * hp.backbone_lr_mult}]
                      if "backbone" in names and parts["backbone"] else [])  # none without cameras
            if groups:
                groups.append({"params": rest, "lr": lr})
            elif not rest:
                continue
            # foreach: one multi-tensor update per group, not one per parameter (CPU defaults to the
            # per-parameter loop; measured on the demo step: optimiser 0.091 -> 0.061 s)
            opts.append(torch.optim.AdamW(groups or rest, lr=lr, weight_decay=hp.weight_decay, foreach=True))
        total = self._total_steps()
        fn = lambda step: warmup_cosine(step, total, hp.warmup_steps, hp.warmup_ratio, hp.min_lr_ratio)  # noqa: E731
        return opts, [{"scheduler": torch.optim.lr_scheduler.LambdaLR(o, fn), "interval": "step"} for o in opts]

    def _total_steps(self) -> int:
        try:
            total = self.trainer.estimated_stepping_batches
        except Exception:  # noqa: BLE001 - no trainer attached (unit use)
            total = float("inf")
        return int(total) if math.isfinite(total) else max(1, self.hparams.warmup_steps * 2)

    # --------------------------------------------------------------- checkpoints
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["coirl_skipped_steps"] = self.skipped_steps

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """Restore the skip count; rename the keys of checkpoints written before the Planner
        (``encoder.*`` -> ``planner.encoder.*``, likewise actors, temporal, motion)."""
        self.skipped_steps = int(checkpoint.get("coirl_skipped_steps", 0))
        state = checkpoint.get("state_dict", {})
        if any(k.startswith(PLANNER_KEYS) for k in state):
            checkpoint["state_dict"] = {("planner." + k if k.startswith(PLANNER_KEYS) else k): v for k, v in state.items()}
