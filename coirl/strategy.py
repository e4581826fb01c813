"""IL-RL integration strategies (paper Table "IL-RL integration", option ``model.strategy``).

One frozen :class:`Strategy` row per strategy: who plays which role, which losses are active at
an iteration, which actor's frame-T-3 pass trains the world model, and the optimiser groups.
A new strategy is one row of :data:`STRATEGIES`.

==============  ==========  ==========  ===========  ==================  ==========================
strategy        IL role     RL role     schedule     world model         what is trained
==============  ==========  ==========  ===========  ==================  ==========================
decoupled       il          rl          joint        IL actor            IL actor by L_IL, RL actor
                                                                         by L_RL (CoIRL-AD)
loss_merging    il          il          joint        IL actor            one actor by L_IL + L_RL
interval        il          il          alternate    IL steps only       one actor, L_IL on even,
                                                                         L_RL on odd iterations
two_stage       il          il          sequential   always              one actor, L_IL before
                                                                         ``rl_start_step``, L_RL after
pure_il         il          --          il_only      IL actor            LAW: L_IL only
pure_rl         --          rl          rl_only      always              one actor by L_RL, the
                                                                         world model by alpha L_wm
==============  ==========  ==========  ===========  ==================  ==========================

Schedules, at iteration ``step`` with ``model.rl_start_step = s`` (IL on, RL on):
``joint`` (True, step >= s); ``alternate`` (even, odd); ``sequential`` (step < s, step >= s);
``il_only`` (True, False); ``rl_only`` (False, True).

World model: while L_IL is on, the IL actor's T-3 tokens and plan train it (L_wm is part of
L_IL). In iterations without L_IL it keeps learning (for imagination) when
``wm_in_rl_steps`` (pure RL, the two-stage RL stage: the one actor), and rests otherwise
(interval RL steps).

Optimisers: ``optimizers`` lists ``(side, parts)``, one AdamW per side, in order: the parts it
steps (the module maps the names to parameters; absent parts are skipped, an empty optimiser
is not built) and its learning rate (``lr`` for the ``il`` side, ``rl_lr`` for ``rl``). Every
row uses the same layout today: the IL side (the backbone, in its own group at ``lr x
backbone_lr_mult``, the rest of the shared encoder, the world model, the temporal fusion, the
IL actor) and the RL side (an RL actor that is not the IL actor, the critic, CQL's Q fusion).
So the RL and BC gradients that reach the shared encoder are clipped and stepped with the IL
side's optimiser.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from coirl.config import check_choice

SCHEDULES: dict[str, Callable[[int, int], tuple[bool, bool]]] = {
    "joint": lambda step, start: (True, step >= start),
    "alternate": lambda step, start: (step % 2 == 0, step % 2 == 1),
    "sequential": lambda step, start: (step < start, step >= start),
    "il_only": lambda step, start: (True, False),
    "rl_only": lambda step, start: (False, True),
}
IL_SIDE: tuple[str, ...] = ("backbone", "encoder", "world_model", "temporal", "il_actor")
RL_SIDE: tuple[str, ...] = ("rl_actor", "critic", "q_fuse")
OPTIMIZERS: tuple[tuple[str, tuple[str, ...]], ...] = (("il", IL_SIDE), ("rl", RL_SIDE))


@dataclass(frozen=True)
class Strategy:
    """One integration strategy (see the module docstring's table)."""

    name: str
    il: str | None  # the actor trained by L_IL, or None
    rl: str | None  # the actor trained by L_RL, or None (may be the IL actor)
    schedule: str
    wm_in_rl_steps: bool = False
    optimizers: tuple[tuple[str, tuple[str, ...]], ...] = OPTIMIZERS

    @property
    def actors(self) -> list[str]:
        """The actors to build, sorted."""
        return sorted({n for n in (self.il, self.rl) if n is not None})

    def active(self, step: int, rl_start_step: int = 0) -> tuple[bool, bool]:
        """(L_IL on, L_RL on) at iteration ``step``."""
        il_on, rl_on = SCHEDULES[self.schedule](step, rl_start_step)
        return il_on and self.il is not None, rl_on and self.rl is not None

    def wm_owner(self, il_on: bool) -> str | None:
        """The actor whose T-3 pass trains the world model this iteration, or None (no L_wm)."""
        if il_on:
            return self.il
        return self.rl if self.wm_in_rl_steps else None


STRATEGIES: dict[str, Strategy] = {s.name: s for s in (
    Strategy("decoupled", il="il", rl="rl", schedule="joint"),
    Strategy("loss_merging", il="il", rl="il", schedule="joint"),
    Strategy("interval", il="il", rl="il", schedule="alternate"),
    Strategy("two_stage", il="il", rl="il", schedule="sequential", wm_in_rl_steps=True),
    Strategy("pure_il", il="il", rl=None, schedule="il_only"),
    Strategy("pure_rl", il=None, rl="rl", schedule="rl_only", wm_in_rl_steps=True),
)}


def get_strategy(name: str) -> Strategy:
    """The row of ``model.strategy=name`` (a one-line error naming the option otherwise)."""
    check_choice("model.strategy", name, tuple(STRATEGIES))
    return STRATEGIES[name]
