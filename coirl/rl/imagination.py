"""Multi-step imagination in the latent world model (issue 31 item 1, ``model.imagination_horizon H``).

One loop over the world model, :func:`imagine`: ``s_{k+1} = WM(s_k, tau_k)`` for k < H, the plans
either given (``[*, H, n, 2]``) or drawn at each imagined state by a callback (re-planning).
H = 1 is the paper's single imagined step.

With H > 1 the RL actor re-plans at every imagined state (:func:`imagined_chains`): G chains per
group, chain k's plan ``a_k ~ pi(. | s_k)`` drawn as the group's sampler draws step 0 (step-aware:
group i perturbs step i; naive: every step), ``s_{k+1} = WM(s_k, a_k)``. An imagined state has no
ego status or camera motion of its own: the actor's ego input (``model.ego_status``,
``model.motion``) is frame T's, held along the chain. Each chain executes the
first step of each of its plans; :func:`executed_trajectory` puts those steps, each plan in the
ego frame of its own imagined state, into the frame of s_0, and fills the logged horizon with the
rest of the last plan. The reward code scores that n-step trajectory, so H = 1 scores exactly the
sampled plan of today.

Log pi of a chain is the sum over its H plans of ``sum_t log pi_t(a_{k,t} | s_k)`` at detached
samples (the paper's score-function estimator). Every step of a plan counts, not only the
executed one: the world model reads the whole plan, so its later steps move the next imagined
state and with it the return; and for H = 1 this is today's ``logp``.

A caveat that is the world model's, not this loop's: it is trained on LAW's transition
``s_{T-3} -> s_T``, 1.5 s; the chain re-plans every 0.5 s on its output (``docs/imagination.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import torch
from torch import Tensor, nn

from coirl.config import UserError
from coirl.rl.sampling import gaussian_log_prob

PlanFn = Callable[[int, Tensor], Tensor]  # (k, s_k [*, N_t, D]) -> tau_k [*, n, 2]
Policy = Callable[[Tensor], tuple[Tensor, Tensor]]  # tokens [M, N_t, D] -> (mu [M, n, 2], sigma [M, n])
IMAGINATION_METHODS: tuple[str, ...] = ("adcgs", "pggs")  # the RL methods that support H > 1


def imagine(world_model: nn.Module | Callable[[Tensor, Tensor], Tensor], s0: Tensor, plans: Tensor | PlanFn,
            horizon: int | None = None) -> tuple[Tensor, Tensor]:
    """The one loop over the world model: ``s_{k+1} = WM(s_k, tau_k)``, k = 0 .. H-1.

    ``s0 [*a, N_t, D]``; ``plans`` either ``[*b, H, n, 2]`` (tau_k = ``plans[..., k, :, :]``; the
    leading dims broadcast against s0's from the left, as the world model's) or a callback
    ``(k, s_k) -> tau_k [*, n, 2]`` with ``horizon`` H. Returns (states ``[*, H+1, N_t, D]``
    with ``states[..., 0, :, :]`` = s0 broadcast, plans ``[*, H, n, 2]``).
    """
    if isinstance(plans, Tensor):
        if plans.dim() < 3 or plans.shape[-1] != 2:
            raise ValueError(f"imagine: plans must be [*, H, n, 2], got {tuple(plans.shape)}")
        given = plans
        horizon = plans.shape[-3] if horizon is None else horizon
        if horizon != given.shape[-3]:
            raise ValueError(f"imagine: horizon {horizon} but plans hold {given.shape[-3]} steps")
        plans = lambda k, s: given[..., k, :, :]  # noqa: E731
    if horizon is None or horizon < 1:
        raise ValueError(f"imagine: horizon must be >= 1, got {horizon}")
    states, taus = [s0], []
    for k in range(horizon):
        tau = plans(k, states[-1])
        taus.append(tau)
        states.append(world_model(states[-1], tau))
    lead = states[-1].shape[:-2]
    states = [_left_expand(s, lead) for s in states]
    taus = [_left_expand(t, lead) for t in taus]
    return torch.stack(states, dim=-3), torch.stack(taus, dim=-3)


def _left_expand(x: Tensor, lead: torch.Size) -> Tensor:
    """``x [*a, r, c]`` expanded to ``[*lead, r, c]``, its leading dims aligned from the left."""
    a = x.shape[:-2]
    return x.reshape(*a, *([1] * (len(lead) - len(a))), *x.shape[-2:]).expand(*lead, *x.shape[-2:])


def rotate(xy: Tensor, angle: Tensor) -> Tensor:
    """Rotate 2D vectors ``xy [*, m, 2]`` by ``angle [*]`` (radians, counter-clockwise)."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1)


def executed_trajectory(plans: Tensor, still_eps: float = 1e-2) -> tuple[Tensor, Tensor]:
    """The executed ego motion of H re-plans, in the ego frame of the first state.

    ``plans [*, H, n, 2]``: plan k in the ego frame of imagined state k (forward = +y, as the
    dataset's plans). The ego executes the first step of each plan; after a step longer than
    ``still_eps`` metres its frame turns to that step's heading (``atan2 - pi / 2``), else it
    keeps its heading. Returns (``executed [*, H, 2]``: the H executed displacements,
    ``scored [*, n, 2]``: those of plans 0 .. H-2, then plan H-1's first n - H + 1 steps;
    H = 1 gives plan 0 itself).
    """
    H, n = plans.shape[-3], plans.shape[-2]
    if H > n:
        raise ValueError(f"executed_trajectory: H = {H} re-plans leave the logged horizon of n = {n} steps")
    heading = torch.zeros(plans.shape[:-3], dtype=plans.dtype, device=plans.device)  # frame k's yaw in frame 0
    executed, last = [], plans[..., 0, :, :]
    for k in range(H):
        plan = plans[..., k, :, :] if k == 0 else rotate(plans[..., k, :, :], heading)
        step = plan[..., 0, :]
        executed.append(step)
        moving = step.norm(dim=-1) > still_eps
        heading = torch.where(moving, torch.atan2(step[..., 1], step[..., 0]) - math.pi / 2, heading)
        last = plan
    executed_t = torch.stack(executed, dim=-2)
    scored = torch.cat([executed_t[..., : H - 1, :], last[..., : n - H + 1, :]], dim=-2)
    return executed_t, scored


def noise_mask(K: int, n: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """Which steps group i's sampler draws, ``[K, 1, n, 1]``: step-aware (K = n) step i only,
    naive (K = 1) every step."""
    if K == 1:
        return torch.ones(1, 1, n, 1, device=device, dtype=dtype)
    if K != n:
        raise ValueError(f"noise_mask: K = {K} groups is neither naive (1) nor step-aware (n = {n})")
    return torch.eye(n, device=device, dtype=dtype)[:, None, :, None]


def imagined_chains(world_model: nn.Module, policy: Policy, s0: Tensor, actions0: Tensor, logp0: Tensor,
                    horizon: int, generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """G chains per group of H imagined states, the RL actor re-planning at each.

    ``s0 [B, N_t, D]`` (detached), ``actions0 [B, K, G, n, 2]`` (the sampler's detached draws at
    s0, plan 0 of every chain) and their ``logp0 [B, K, G]``; ``policy`` maps imagined tokens to
    the RL actor's (mu, sigma). Plans k >= 1 are drawn at detached means plus
    :func:`noise_mask` x sigma x eps. The world model runs without gradient; log pi keeps the
    gradient to the policy at every imagined state. Returns ``plans [B, K, G, H, n, 2]``,
    ``logp [B, K, G]`` (summed over the H plans), ``end_state [B, K, G, N_t, D]`` (s_H),
    ``states [B, K, G, H+1, N_t, D]``.
    """
    B, K, G, n, _ = actions0.shape
    mask = noise_mask(K, n, actions0.device, actions0.dtype)
    logps = [logp0]

    def replan(k: int, s_k: Tensor) -> Tensor:
        if k == 0:
            return actions0
        mu, sigma = policy(s_k.reshape(B * K * G, *s_k.shape[-2:]))
        mu, sigma = mu.reshape(B, K, G, n, 2), sigma.reshape(B, K, G, n)
        eps = torch.randn(B, K, G, n, 2, generator=generator, device=mu.device, dtype=mu.dtype)
        a = mu.detach() + mask * sigma.detach()[..., None] * eps
        logps.append(gaussian_log_prob(a, mu, sigma).sum(-1))
        return a

    def step(s: Tensor, a: Tensor) -> Tensor:
        with torch.no_grad():
            return world_model(s, a)

    s0_g = s0[:, None, None].expand(B, K, G, *s0.shape[1:])
    states, plans = imagine(step, s0_g, replan, horizon)
    return {"plans": plans, "logp": torch.stack(logps, 0).sum(0), "end_state": states[..., -1, :, :],
            "states": states}


def check_horizon(hp: Mapping, n_steps: int) -> int:
    """``model.imagination_horizon`` H, checked against what supports it; returns H."""
    H = int(hp.get("imagination_horizon", 1))
    if not 1 <= H <= n_steps:
        raise UserError(f"model.imagination_horizon must be in 1 .. n_steps = {n_steps} (the logged horizon), got {H}")
    if H == 1:
        return H
    if hp["rl_method"] not in IMAGINATION_METHODS:
        raise UserError(f"model.imagination_horizon={H} needs model.rl_method one of {', '.join(IMAGINATION_METHODS)}"
                        f", got {hp['rl_method']!r} (ppo_lite samples a behaviour policy, cql has no world model)")
    if hp["pg_estimator"] != "score_function":
        raise UserError(f"model.imagination_horizon={H} needs model.pg_estimator score_function (the release's "
                        f"arithmetic is one step), got {hp['pg_estimator']!r}")
    if hp.get("pggs_form", "paper") != "paper":
        raise UserError(f"model.imagination_horizon={H} needs model.pggs_form paper, got {hp['pggs_form']!r}")
    return H
