"""Competition between the IL actor and the RL actor (paper s.3.4; as the authors' release runs it).

Every training iteration each actor's mean trajectory is scored; the scores
are accumulated. Every ``every_n_steps`` iterations the accumulated scores,
averaged over ranks, are compared. With ``D = |S_il - S_rl|`` and the
thresholds ``gap_scale x min_gap``, ``gap_scale x max_gap``:

* ``D <= min_gap``: keep both;
* ``min_gap < D < max_gap``: soft merge, ``loser = p * loser + (1 - p) * winner``;
* ``D >= max_gap``: the loser's exchanged modules are replaced by the winner's.

What is accumulated, exactly as the release (``CompetitiveLearningMachine``):
each iteration adds, per actor, the mean over the batch of the per-sample score
(:func:`coirl.callbacks.competition_score.competition_score`); after ``k = every_n_steps``
iterations the sums are averaged over the ranks.  The release runs batch 1 per
GPU on 8 GPUs, so its ``S`` is the sum over k = 100 iterations of the 8 GPUs'
mean, i.e. ``k`` times the mean per-sample score over the 800 samples.  Here
too ``S = k x`` (mean per-sample score over the window), whatever the batch
size and the number of ranks (equal batches on every rank): they change the
noise of that mean, not its scale.  So the thresholds 1 / 10 of the paper
(k = 100, ``score="release"``, per-sample scores in [0, 1]) say: keep when the
actors' mean per-sample scores differ by at most 0.01, replace from 0.1 on.

``min_gap`` and ``max_gap`` are on that scale: the release score summed over
k iterations.  They are used as given times ``gap_scale``, which is for the
user to set where the scale differs, for two reasons:

* ``every_n_steps`` other than 100: the sums grow with k, so thresholds
  calibrated for k = 100 mean ``100 / k`` times larger per-sample differences;
  ``gap_scale = k / 100`` keeps their per-sample meaning (we keep the release's
  definition, a sum, rather than rescale silently).
* ``score`` other than ``"release"``: ``"l2"`` is in metres.  For a plan off by
  a constant per-step displacement error ``e`` (small), the release score drops
  by ``e`` per sample, the mean position error over n = 6 steps grows by
  ``(n + 1) / 2 x e = 3.5 e``: ``gap_scale = 3.5`` puts the thresholds on the
  same footing.  ``"reward"`` (exp(-position error), per step) also falls by
  ``3.5 e`` for small ``e`` but saturates for errors of metres, so no single
  factor fits; the release score is the one the thresholds were made for.

No automatic factor is applied: one derived from a small-error expansion would
be a guess presented as a calibration.  Left unset (``None``, meaning 1) with a
score other than ``"release"``, a warning says so.

With ``score_on="holdout"`` the scores are not accumulated on the training
batches but computed at each comparison on held-out train scenes
(``--data.holdout_scenes``), both actors in eval mode: on a small world the
training batches are seen many times, so their scores reward in-sample fit, and
the actor that fits its training batches best (usually the RL actor, which
optimises that very reward) wins and is merged into the IL actor even where it
generalises worse. The held-out score is scaled by ``every_n_steps`` (``k`` times
the mean per-sample score, what the accumulation gives for the same per-sample
score), so ``min_gap`` and ``max_gap`` keep their meaning.

Only the modules named in ``modules`` are exchanged (the release's set by
default, plus :data:`INPUT_EMBEDDINGS` when the actors have them). The decision depends
only on all-reduced scores and the arithmetic is
deterministic, so under DDP the weights stay bit-identical on every rank.
"""

from __future__ import annotations

import json
import os
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.fabric.utilities.apply_func import move_data_to_device
from torch import Tensor, nn

from lightning.pytorch.utilities import rank_zero_warn

from coirl.atomic import atomic_write_text
from coirl.callbacks.competition_score import COMPETITION_SCORES, competition_score
from coirl.config import UserError

RELEASE_MODULES: tuple[str, ...] = (
    "latent.view_queries",
    "latent.view_decoders",
    "latent.position_encoder",
    "waypoint_queries",
    "waypoint_decoder",
    "planning_head",
)
# Ours, not the release's (whose actors read the cameras only): the actor's embedding of its
# extra per-sample input (``ego_embed``: ego status and/or the camera motion of model.motion),
# added to the waypoint queries. With the default set it is exchanged with them: exchanging the
# waypoint decoder and planning head without it pairs the winner's decoder with the loser's
# embedding of the motion. Measured on the demo (seed 0): the RL actor replaced the IL actor's
# exchanged modules at iteration 500, and at 600 the IL actor was 0.20 m worse than the RL actor
# on validation (2.297 against 2.097 m); giving it the RL actor's ego_embed closed about half
# of the gap at once.
INPUT_EMBEDDINGS: tuple[str, ...] = ("ego_embed",)
# The rest of an actor's decision path (ours, issue 24; ``exchange="decision_path"``): the
# backward-planning attention, whose output replaces the waypoint features, and the sigma head.
# The release does not exchange them, so after a merge the winner's waypoint decoder and planning
# head run on the loser's attention (measured on the demo plans: an L2 transient of ~0.2 m of the
# merged actor at the next validation).
DECISION_PATH: tuple[str, ...] = ("waypoint_attn", "stochastic_head")
EXCHANGES: tuple[str, ...] = ("release", "decision_path")
KEEP, MERGE, REPLACE = "keep", "merge", "replace"
MODES: tuple[str, ...] = ("exchange", "observe", "disabled")
COLLISION_PROTOCOLS: tuple[str, ...] = ("raster", "exact")


def default_modules(actor: nn.Module) -> list[str]:
    """The release's set for ``actor``: its tokenizer's exchanged submodules (``latent.<name>`` of
    ``actor.latent.exchange_names()``: the view queries, decoders and position encoder of the camera
    path, the privileged or blind perception's own tokenizer otherwise; :mod:`coirl.model.planner`),
    then the waypoint queries, waypoint decoder and planning head."""
    names = getattr(getattr(actor, "latent", None), "exchange_names", None)
    tokenizer = [f"latent.{n}" for n in names()] if names is not None else list(RELEASE_MODULES[:3])
    return [*tokenizer, *RELEASE_MODULES[3:]]


def exchanged_tensors(actor: nn.Module, name: str) -> list[Tensor]:
    """Parameters and buffers of ``actor``'s submodule (or parameter) ``name``, in a fixed order."""
    try:
        mod = actor.get_submodule(name)
    except AttributeError:
        mod = None
    if isinstance(mod, nn.Module):
        return [t for _, t in sorted(mod.named_parameters(), key=lambda kv: kv[0])] + [
            t for _, t in sorted(mod.named_buffers(), key=lambda kv: kv[0])
        ]
    try:
        return [actor.get_parameter(name)]
    except AttributeError:
        raise UserError(f"Competition.modules: the actor has no module or parameter named {name!r}") from None


def decide(score_il: float, score_rl: float, min_gap: float, max_gap: float) -> tuple[str, str | None]:
    """(action, winner) for the accumulated scores; winner is None when kept."""
    gap = abs(score_il - score_rl)
    if gap <= min_gap:
        return KEEP, None
    winner = "il" if score_il > score_rl else "rl"
    return (REPLACE if gap >= max_gap else MERGE), winner


@torch.no_grad()
def exchange(winner: nn.Module, loser: nn.Module, modules: list[str], action: str, p: float) -> None:
    """Merge or replace ``loser``'s exchanged modules with ``winner``'s, in place."""
    for name in modules:
        for w, l in zip(exchanged_tensors(winner, name), exchanged_tensors(loser, name), strict=True):
            if action == REPLACE or not torch.is_floating_point(l):
                l.copy_(w)
            else:
                l.mul_(p).add_(w, alpha=1.0 - p)


class Competition(pl.Callback):
    """Competitive exchange of knowledge between the two actors."""

    def __init__(
        self,
        every_n_steps: int = 100,
        min_gap: float = 1.0,
        max_gap: float = 10.0,
        p: float = 0.5,
        modules: list[str] | None = None,
        score: str = "release",
        score_on: str = "train",
        gap_scale: float | None = None,
        collision_protocol: str = "raster",
        mode: str = "exchange",
        exchange: str = "release",
        measure_exchange: bool = False,
    ) -> None:
        """See the module docstring; ``min_gap`` / ``max_gap`` are on the release score's
        scale (summed over ``every_n_steps`` iterations) and multiplied by ``gap_scale``;
        ``collision_protocol`` is the release score's collision check ("raster": the
        ST-P3 raster of the metric, as the release; "exact": box overlap, on device).
        ``mode``: ``exchange`` (the paper), ``observe`` (score, decide and log, never exchange:
        what the competition would do, with both actors left to their own losses) or ``disabled``.
        A module with one actor (LAW, the single-actor strategies) has no competition.
        ``exchange``: the exchanged set when ``modules`` is not given: ``release`` (the release's
        modules, plus ``ego_embed``) or ``decision_path`` (also the waypoint attention and the sigma
        head, where both actors have them: the whole path from tokens to plan)."""
        if exchange not in EXCHANGES:
            raise UserError(f"Competition.exchange={exchange!r} is not one of {', '.join(EXCHANGES)}")
        if mode not in MODES:
            raise UserError(f"Competition.mode={mode!r} is not one of {', '.join(MODES)}")
        if every_n_steps < 1:
            raise UserError(f"Competition.every_n_steps={every_n_steps} must be >= 1")
        if not min_gap <= max_gap:
            raise UserError(f"Competition: min_gap={min_gap} must not exceed max_gap={max_gap}")
        if not 0.0 <= p <= 1.0:
            raise UserError(f"Competition.p={p} must lie in [0, 1]")
        if score not in COMPETITION_SCORES:
            raise UserError(f"Competition.score={score!r} is not one of {', '.join(COMPETITION_SCORES)}")
        if score_on not in ("train", "holdout"):
            raise UserError(f"Competition.score_on={score_on!r} is not one of train, holdout")
        if gap_scale is not None and not gap_scale > 0:
            raise UserError(f"Competition.gap_scale={gap_scale} must be > 0")
        if collision_protocol not in COLLISION_PROTOCOLS:
            raise UserError(f"Competition.collision_protocol={collision_protocol!r} is not one of raster, exact")
        if gap_scale is None and score != "release":
            rank_zero_warn(
                f"Competition(score={score!r}): min_gap / max_gap are on the release score's scale; "
                "set Competition.gap_scale for this score (e.g. 3.5 for l2), or to 1.0 to keep them as they are"
            )
        self.mode = mode
        self.active = False  # set in setup: on, and the module has an IL and an RL actor
        self.every_n_steps = every_n_steps
        self.min_gap = min_gap
        self.max_gap = max_gap
        self.gap_scale = 1.0 if gap_scale is None else float(gap_scale)
        self.p = p
        self.modules = list(modules) if modules is not None else list(RELEASE_MODULES)
        self._default_modules = modules is None
        self.exchange = exchange
        self.measure_exchange = measure_exchange
        self.score = score
        self.score_on = score_on
        self.collision_protocol = collision_protocol
        self.acc = {"il": 0.0, "rl": 0.0}
        self.wins = {"il": 0, "rl": 0}
        self.comparisons = 0
        self.history: list[dict[str, Any]] = []

    # -------------------------------------------------------------- checks
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        actors = getattr(pl_module, "actors", {})
        self.active = self.mode != "disabled" and "il" in actors and "rl" in actors
        if not self.active:
            return
        if self._default_modules:
            base = default_modules(actors["il"])  # the camera path's: RELEASE_MODULES
            self.modules = [*base, *(n for n in self.modules if n not in base and n not in RELEASE_MODULES)]
            extra = INPUT_EMBEDDINGS + (DECISION_PATH if self.exchange == "decision_path" else ())
            for name in extra:
                present = [getattr(actors[k], name, None) is not None for k in ("il", "rl")]
                if all(present) and name not in self.modules:
                    self.modules.append(name)
        for name in self.modules:
            a, b = exchanged_tensors(actors["il"], name), exchanged_tensors(actors["rl"], name)
            if [t.shape for t in a] != [t.shape for t in b]:
                raise UserError(f"Competition.modules: {name!r} has different shapes in the IL and RL actors")
        if self.score_on == "holdout" and stage == "fit":
            dm = trainer.datamodule
            if dm is None or not hasattr(dm, "holdout_dataloader") or not dm.hparams.get("holdout_scenes", 0):
                raise UserError("Competition(score_on='holdout') needs a datamodule with held-out scenes: "
                                 "set --data.holdout_scenes > 0")

    # ------------------------------------------------------------ training
    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if not self.active:
            return
        if self.score_on == "train":
            plans = outputs["plans"]
            for name in ("il", "rl"):
                s = competition_score(plans[name], batch, pl_module.reward_cfg, self.score, self.collision_protocol)
                self.acc[name] += float(s.mean())
        if trainer.global_step % self.every_n_steps == 0:
            if self.score_on == "holdout":
                self.acc = self.holdout_scores(trainer, pl_module)
            self.compare(trainer, pl_module)

    @torch.no_grad()
    def holdout_scores(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> dict[str, float]:
        """``every_n_steps`` x this rank's mean per-sample score of each actor's mean plan on
        its shard of the held-out scenes, both actors in eval mode (as deployed).  Under DDP
        :meth:`compare` averages the ranks' values (shards differ by at most one sample)."""
        loader = trainer.datamodule.holdout_dataloader(trainer.global_rank, trainer.world_size)
        was_training = pl_module.training
        pl_module.eval()
        total, n = {"il": 0.0, "rl": 0.0}, 0
        try:
            with trainer.strategy.precision_plugin.forward_context():
                for batch in loader:
                    batch = move_data_to_device(batch, pl_module.device)
                    plans = pl_module.planner.plan_batch(batch)
                    for name in total:
                        s = competition_score(plans[name].float(), batch, pl_module.reward_cfg, self.score,
                                              self.collision_protocol)
                        total[name] += float(s.sum())
                    n += batch["img"].shape[0]
        finally:
            pl_module.train(was_training)
        return {k: self.every_n_steps * v / max(n, 1) for k, v in total.items()}

    def compare(self, trainer: pl.Trainer | None, pl_module: pl.LightningModule) -> tuple[str, str | None]:
        """Reduce the accumulated scores over ranks, decide, exchange, reset."""
        scores = torch.tensor([self.acc["il"], self.acc["rl"]], dtype=torch.float64, device=pl_module.device)
        if trainer is not None and trainer.world_size > 1:
            scores = trainer.strategy.reduce(scores, reduce_op="mean")
        s_il, s_rl = float(scores[0]), float(scores[1])
        action, winner = decide(s_il, s_rl, self.gap_scale * self.min_gap, self.gap_scale * self.max_gap)
        row: dict[str, Any] = {"score_il": s_il, "score_rl": s_rl, "action": action, "winner": winner}
        if winner is not None:
            loser = "rl" if winner == "il" else "il"
            if self.mode == "exchange":
                exchange(pl_module.actors[winner], pl_module.actors[loser], self.modules, action, self.p)
                if self.measure_exchange and self.score_on == "holdout" and trainer is not None:
                    after = self.holdout_scores(trainer, pl_module)
                    if trainer.world_size > 1:
                        after = dict(zip(after, trainer.strategy.reduce(torch.tensor(
                            [after["il"], after["rl"]], dtype=torch.float64, device=pl_module.device), reduce_op="mean")
                            .tolist()))
                    row.update(score_il_after=after["il"], score_rl_after=after["rl"])
            self.wins[winner] += 1
        self.comparisons += 1
        row["step"] = trainer.global_step if trainer is not None else self.comparisons
        row["exchanged"] = winner is not None and self.mode == "exchange"
        self.history.append(row)
        if trainer is not None:
            pl_module.log_dict(
                {
                    "competition/wins_il": float(self.wins["il"]),
                    "competition/wins_rl": float(self.wins["rl"]),
                    "competition/score_gap": s_il - s_rl,
                    "competition/action": {KEEP: 0.0, MERGE: 1.0, REPLACE: 2.0}[action],
                },
                on_step=True,
                on_epoch=False,
            )
        self.acc = {"il": 0.0, "rl": 0.0}
        return action, winner

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Write the comparison history to ``<log_dir>/competition.json`` (atomic) for reports."""
        if not self.active:
            return
        log_dir = trainer.log_dir  # a collective under DDP: every rank must ask
        if trainer.is_global_zero and log_dir:
            atomic_write_text(os.path.join(log_dir, "competition.json"),
                              json.dumps({"wins": self.wins, "history": self.history}))

    # --------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {"acc": dict(self.acc), "wins": dict(self.wins), "comparisons": self.comparisons, "history": list(self.history)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.acc = dict(state_dict["acc"])
        self.wins = dict(state_dict["wins"])
        self.comparisons = int(state_dict["comparisons"])
        self.history = list(state_dict.get("history", []))
