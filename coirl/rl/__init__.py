"""RL math of CoIRL-AD: group sampling, advantages (ADCGS / PGGS), losses."""

from coirl.rl.advantages import adcgs, group_zscore, pggs
from coirl.rl.losses import (
    actor_loss,
    bc_nll,
    cql_penalty,
    critic_loss,
    imitation_l1,
    ppo_lite_loss,
    world_model_mse,
)
from coirl.rl.sampling import gaussian_log_prob, naive_sample, step_aware_sample

__all__ = [
    "actor_loss",
    "adcgs",
    "bc_nll",
    "cql_penalty",
    "critic_loss",
    "gaussian_log_prob",
    "group_zscore",
    "imitation_l1",
    "naive_sample",
    "pggs",
    "ppo_lite_loss",
    "step_aware_sample",
    "world_model_mse",
]
