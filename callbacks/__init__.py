"""Lightning callbacks of CoIRL-AD, each usable alone from YAML."""

from coirl.callbacks.causal_mask import CausalMask
from coirl.callbacks.competition import Competition
from coirl.callbacks.diagnostics import CompetitionDiagnostics
from coirl.callbacks.ema_critic import EMACritic

__all__ = ["CausalMask", "Competition", "CompetitionDiagnostics", "EMACritic"]
