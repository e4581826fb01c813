"""The paper's objective, each weight applied where its equation is built (paper s.3.1, s.3.3).

    L_IL = L_imi + alpha L_wm  (+ L_imi on frame T-3, ``prev_frame_loss``)
    L_RL = rl_weight L_act + critic_weight L_cri + rl_weight beta L_bc  (+ L_bc on frame T-3)

The total of one iteration is the sum of the active parts (:func:`training_objective`), in the
fixed order ``imi, wm, imi_prev, wm_rl, act, cri, bc, bc_prev`` (``wm_rl``: ``wm_on_rl``, ours). One function per RL method builds
L_act and L_cri (:data:`RL_METHODS`: ``adcgs``, ``pggs``, ``ppo_lite``, ``cql``).

Frame T-3 (paper s.3.1, LAW's 1.5 s world-model horizon) is perceived once per iteration
(encoder once, each actor that needs it once) and serves the world-model loss and, with
``prev_frame_loss`` (default, as both releases), its own supervision: L_imi of the IL actor's
T-3 plan (``imi_prev``, the releases' ``prev_frame_loss_waypoint``) and beta L_bc of the RL
actor on T-3 (``bc_prev``, CoIRL-AD's ``prev_frame_loss_rl_bc``). Both apply to every sample,
as in the releases: at a scene start the dataset repeats frame T as T-3, so that sample's
frame-T loss counts twice.

Policy gradient (``pg_estimator``): ``score_function`` (default) is the paper's equation, log pi
at detached samples; ``release`` reproduces the authors' arithmetic, whose actor loss has zero
gradient (:mod:`coirl.rl.sampling`). Note, in the paper's design too: V(s) is one value per
sample, constant within a group, so the group z-score removes it; the learning critic reaches
the actor only through its EMA copy V_ref on imagined states.

``imagination_horizon`` H (issue 31, default 1 = the paper's step): with H > 1 the RL actor
re-plans H times in the world model (:mod:`coirl.rl.imagination`), the rewards score the
executed trajectory and V_ref bootstraps gamma^H at each chain's end (docs/imagination.md).

The hyperparameters come as the module's ``hparams`` mapping (the keys read are named where used).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from coirl.config import UserError
from coirl.rewards import RewardConfig, compute_rewards
from coirl.rl import advantages as adv_fns
from coirl.rl import imagination, instruments
from coirl.rl import losses as L
from coirl.rl.sampling import LOG_PROBS, gaussian_log_prob, naive_sample, step_aware_sample
from coirl.strategy import Strategy

SAMPLERS = {"step_aware": step_aware_sample, "naive": naive_sample}


@dataclass
class Nets:
    """The networks the objective reads besides the planner's actors."""

    world_model: nn.Module
    critic: nn.Module | None = None
    reference_critic: nn.Module | None = None
    q_fuse: nn.Module | None = None
    behaviour_actor: nn.Module | None = None  # PPO-lite's behaviour policy (previous iterate)


@dataclass
class Rollout:
    """Group samples of one RL step: K groups of G trajectories per sample (K = n step-aware, 1 naive).

    ``actions [B, K, G, n, 2]`` (detached), ``logp [B, K, G]`` (sum_t log pi_t under the current
    policy; ``logp_steps [B, K, G, n]`` per step), ``logp_old`` (under the behaviour policy,
    PPO-lite) or None, ``rewards [B, K, G, n]`` and ``returns [B, K, G]`` (their sum),
    ``state [B, N_t, D]`` (the RL actor's detached tokens), ``imagined [B, N_t, D]`` (the world
    model's prediction of ``state`` from the actor's frame T-3, ``critic_on_imagined``) or None.
    With ``imagination_horizon`` H > 1 (issue 31, :mod:`coirl.rl.imagination`): ``plans [B, K,
    G, H, n, 2]`` the chains' re-plans, ``actions`` the executed trajectory that the rewards
    scored, ``end_state [B, K, G, N_t, D]`` the chain's last imagined state s_H and ``logp`` the
    sum over the H plans; H = 1: ``plans`` and ``end_state`` None.
    """

    actions: Tensor
    logp: Tensor
    logp_steps: Tensor
    logp_old: Tensor | None
    rewards: Tensor
    returns: Tensor
    state: Tensor
    imagined: Tensor | None = None
    plans: Tensor | None = None
    end_state: Tensor | None = None
    horizon: int = 1


# ------------------------------------------------------------------------------------- IL side
def wm_loss(world_model: nn.Module, cur: dict, prev: dict, state_grad: bool = True) -> Tensor:
    """L_wm = MSE(WM(s_{T-3}, tau_{T-3}), s_T.detach()) at the 1.5 s horizon (paper s.3.1, LAW).

    ``cur`` / ``prev``: one actor's outputs on frames T and T-3 (``tokens [B, N_t, D]``, ``mu
    [B, n, 2]``). With ``state_grad`` (LAW) the loss also trains the perception through the
    tokens s_{T-3}; without it the world model reads them detached. tau_{T-3} is never detached.
    """
    state = prev["tokens"] if state_grad else prev["tokens"].detach()
    pred = world_model(state, prev["mu"])
    return L.world_model_mse(pred, cur["tokens"].detach())


def il_objective(world_model: nn.Module, batch: dict, cur: dict, prev: dict, hp: Mapping) -> dict[str, Tensor]:
    """L_IL = L_imi + alpha L_wm, and with ``prev_frame_loss`` L_imi on frame T-3 (paper s.3.1).

    ``cur`` / ``prev`` are the IL actor's outputs on frames T and T-3. Reads ``alpha``,
    ``wm_state_grad``, ``prev_frame_loss``, ``imitation_norm``. Returns the weighted parts ``imi``, ``wm``, ``imi_prev``.
    """
    norm = hp["imitation_norm"]
    parts = {"imi": L.imitation_l1(cur["mu"], batch["ego_fut_trajs"], batch["ego_fut_masks"], norm),
             "wm": hp["alpha"] * wm_loss(world_model, cur, prev, hp["wm_state_grad"])}
    if hp["prev_frame_loss"]:
        parts["imi_prev"] = L.imitation_l1(prev["mu"], batch["ego_fut_trajs_prev"], batch["ego_fut_masks_prev"], norm)
    return parts


# ------------------------------------------------------------------------------------- RL side
def dreaming_critic(nets: Nets, ro: Rollout, hp: Mapping) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """A_cri = z-score_G(R + gamma V_ref(WM(s, tau_g)) - V(s)) and L_cri = (V(s) - target)^2 (paper s.3.3).

    With H = ``ro.horizon`` > 1 (issue 31) the bootstrap is gamma^H V_ref(s_H) of each chain's
    last imagined state ``ro.end_state``; H = 1 imagines the one step here.

    With ``critic_on_imagined`` (ours, issue 24) the critic also learns the same target on the
    imagined version of s: ``WM(s_{T-3}, tau_{T-3})`` of the RL actor's logged transition
    (``ro.imagined``), so that V_ref is trained on the kind of state it scores in the advantage.
    Returns (advantage ``[B, K, G]``, critic_weight x L_cri, diagnostics). Reads ``gamma``,
    ``critic_weight``, ``pg_estimator`` (``release``: unbiased std).
    """
    B, K, G = ro.returns.shape
    state = ro.state
    v_s = nets.critic(state)  # [B]
    with torch.no_grad():
        if ro.end_state is None:
            s0 = state.unsqueeze(1).unsqueeze(1).expand(B, K, G, *state.shape[1:])
            s_next = imagination.imagine(nets.world_model, s0, ro.actions.unsqueeze(-3))[0][..., -1, :, :]
        else:
            s_next = ro.end_state
        v_next = nets.reference_critic(s_next)  # [B, K, G]
    gamma = hp["gamma"] ** ro.horizon
    a = adv_fns.adcgs(ro.returns, v_s.detach(), v_next, gamma, unbiased=hp["pg_estimator"] == "release")
    cri = hp["critic_weight"] * L.critic_loss(v_s, a["target"])
    if ro.imagined is not None:
        cri = cri + hp["critic_weight"] * L.critic_loss(nets.critic(ro.imagined), a["target"])
    diag = {"v_s": v_s.mean(), "v_ref_next": v_next.mean(),
            **instruments.critic_signal(ro.returns, v_next, gamma, a["advantage"].detach())}
    return a["advantage"], cri, diag


RLTerms = tuple[dict[str, Tensor], dict[str, Tensor], Tensor]  # ({act, cri}, diagnostics, advantage)


def adcgs(nets: Nets, ro: Rollout, batch: dict, reward_cfg: RewardConfig, hp: Mapping) -> RLTerms:
    """Actor + dreaming critic with group sampling (the paper's method): L_act = -mean(A_cri log pi)."""
    advantage, cri, diag = dreaming_critic(nets, ro, hp)
    return {"act": L.actor_loss(ro.logp, advantage), "cri": cri}, diag, advantage


def pggs(nets: Nets, ro: Rollout, batch: dict, reward_cfg: RewardConfig, hp: Mapping) -> RLTerms:
    """Naive policy gradient with group sampling ("w/o wm"): A = z-score_G(R), no critic.

    ``pggs_form: paper`` (the paper's equation): R and log pi over all n steps, the mean over the
    groups. ``release`` (the release's ``loss_rl_group_sampling``, step-aware groups): group i
    sums the rewards and log pi of steps t <= i only, and the n groups' losses are summed.
    """
    unbiased = hp["pg_estimator"] == "release"
    if hp["pggs_form"] == "release":
        n = ro.rewards.shape[-1]
        upto = torch.ones(n, n, device=ro.rewards.device).tril().bool()[None, :, None, :]  # [1, n(i), 1, n(t)]: t <= i
        returns, logp = (ro.rewards * upto).sum(-1), (ro.logp_steps * upto).sum(-1)  # [B, n, G]
        advantage = adv_fns.pggs(returns, unbiased=unbiased)["advantage"]
        return {"act": -(advantage.detach() * logp).mean(dim=(0, 2)).sum()}, {}, advantage
    advantage = adv_fns.pggs(ro.returns, unbiased=unbiased)["advantage"]
    return {"act": L.actor_loss(ro.logp, advantage)}, {}, advantage


def ppo_lite(nets: Nets, ro: Rollout, batch: dict, reward_cfg: RewardConfig, hp: Mapping) -> RLTerms:
    """PPO-lite (paper appendix "other RL methods"): the dreaming critic's advantage, the clipped
    ratio surrogate against the behaviour policy's log pi. Reads ``ppo_clip``."""
    advantage, cri, diag = dreaming_critic(nets, ro, hp)
    return {"act": L.ppo_lite_loss(ro.logp, ro.logp_old, advantage, clip=hp["ppo_clip"]), "cri": cri}, diag, advantage


def q_value(nets: Nets, state: Tensor, traj: Tensor) -> Tensor:
    """Q(s, tau) of the CQL ablation: state ``[B, N_t, D]``, traj ``[B, M, n, 2]`` -> ``[B, M]``."""
    B, M = traj.shape[:2]
    tok = state[:, None].expand(B, M, *state.shape[1:])
    flat = traj.flatten(2)[:, :, None, :].expand(B, M, state.shape[1], traj.shape[2] * 2)
    return nets.critic(nets.q_fuse(torch.cat([tok, flat], dim=-1)))


def cql(nets: Nets, ro: Rollout, batch: dict, reward_cfg: RewardConfig, hp: Mapping) -> RLTerms:
    """CQL-style offline RL (paper appendix): Q(s, tau) learnt from dataset transitions only (the
    expert's trajectory and its reward) with the conservative penalty on sampled actions; the actor
    follows z-scored Q of its samples. No world model. Reads ``critic_weight``, ``cql_alpha``."""
    B, K, G = ro.returns.shape
    q_expert = q_value(nets, ro.state, batch["ego_fut_trajs"][:, None])[:, 0]  # [B]
    q_samp = q_value(nets, ro.state, ro.actions.flatten(1, 2))  # [B, K*G]
    expert_ret = compute_rewards(batch["ego_fut_trajs"][:, None], batch, reward_cfg)["reward"].sum(-1)[:, 0]
    cri = hp["critic_weight"] * ((q_expert - expert_ret).pow(2).mean() + L.cql_penalty(q_expert, q_samp, hp["cql_alpha"]))
    advantage = adv_fns.group_zscore(q_samp.detach().reshape(B, K, G), unbiased=hp["pg_estimator"] == "release")
    return {"act": L.actor_loss(ro.logp, advantage), "cri": cri}, {"v_s": q_expert.mean()}, advantage


RL_METHODS: dict[str, Callable[..., RLTerms]] = {"adcgs": adcgs, "pggs": pggs, "ppo_lite": ppo_lite, "cql": cql}
CRITIC_METHODS: tuple[str, ...] = ("adcgs", "ppo_lite", "cql")  # the RL methods that read a critic


def rollout(planner: nn.Module, nets: Nets, batch: dict, cur: dict, reward_cfg: RewardConfig, hp: Mapping,
            actor: nn.Module | None = None) -> tuple[Rollout, Tensor, dict[str, Tensor]]:
    """Group sampling from the RL actor's policy (or PPO-lite's behaviour policy) and the rewards of
    every sample (paper s.3.3). Returns (rollout, per-step rewards ``[B, K, G, n]``, diagnostics).
    Reads ``sampling``, ``pg_estimator``, ``group_size``, ``imagination_horizon`` H (default 1).
    With H > 1 the samples start G chains of H re-plans of the RL ``actor`` in the world model
    (:func:`coirl.rl.imagination.imagined_chains`) and the rewards score the executed trajectory."""
    mu, sigma = cur["mu"], cur["sigma"]
    B, n, _ = mu.shape
    sampler = SAMPLERS[hp["sampling"]]
    if nets.behaviour_actor is not None:
        # PPO-lite: roll out the behaviour policy (previous iterate), score under the current one
        frames = cur["frames"]
        feats, hw, h_w = frames["feats"], frames["hw"], frames["img_hw"]
        with torch.no_grad():
            old = nets.behaviour_actor.plan(
                nets.behaviour_actor.encode(feats.detach(), hw, batch["lidar2img"], h_w), batch["ego_fut_cmd"],
                planner.ego_input(frames, batch.get("ego_his_trajs")),
            )
        s = sampler(old["mu"], old["sigma"], hp["group_size"], estimator=hp["pg_estimator"])
        logp_old = s["logp"].detach()
        logp_steps = gaussian_log_prob(s["actions"], mu[:, None, None], sigma[:, None, None])
        logp = logp_steps.sum(-1)
    else:
        s = sampler(mu, sigma, hp["group_size"], estimator=hp["pg_estimator"])
        logp_old, logp, logp_steps = None, s["logp"], s["logp_steps"]
    actions = s["actions"]  # [B, K, G, n, 2]; logp [B, K, G]
    K, G = actions.shape[1], actions.shape[2]
    H, plans, end_state = int(hp.get("imagination_horizon", 1)), None, None
    if H > 1:  # issue 31: re-plan H times in the world model; the executed trajectory is what is scored
        if actor is None:
            raise ValueError("rollout: model.imagination_horizon > 1 needs the RL actor to re-plan")
        cmd = batch["ego_fut_cmd"]
        ego = planner.ego_input(cur["frames"], batch.get("ego_his_trajs")) if "frames" in cur else None
        ego = None if ego is None else ego.detach()  # frame T's ego status / motion, held along the chain

        def policy(tokens: Tensor) -> tuple[Tensor, Tensor]:
            reps = tokens.shape[0] // B
            out = actor.plan(tokens, cmd.repeat_interleave(reps, dim=0),
                             None if ego is None else ego.repeat_interleave(reps, dim=0))
            return out["mu"], out["sigma"]

        chains = imagination.imagined_chains(nets.world_model, policy, cur["tokens"].detach(), actions, logp, H)
        plans, end_state, logp = chains["plans"], chains["end_state"], chains["logp"]
        actions = imagination.executed_trajectory(plans)[1]
    terms = compute_rewards(actions.reshape(B, K * G, n, 2), batch, reward_cfg)
    rewards = terms["reward"].reshape(B, K, G, n)
    returns = rewards.sum(-1)  # [B, K, G]
    diag = {
        "reward_mean": returns.mean(),
        "reward_group_spread": returns.std(-1, unbiased=False).mean(),
        **{f"reward_{k}": v.mean() for k, v in terms.items() if k != "reward"},
        **{f"sigma_step{i + 1}": sigma[:, i].mean() for i in range(n)},
        **instruments.sigma_floor(sigma.detach(), hp["sigma_min"]),
    }
    if "collision" in terms:
        diag.update(instruments.collision_signal(terms["collision"].reshape(B, K, G, n)))
    ro = Rollout(actions, logp, logp_steps, logp_old, rewards, returns, cur["tokens"].detach(), plans=plans,
                 end_state=end_state, horizon=H)
    return ro, rewards, diag


def rl_objective(planner: nn.Module, nets: Nets, batch: dict, cur: dict, prev: dict | None, reward_cfg: RewardConfig,
                 hp: Mapping, actor: nn.Module | None = None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """L_RL = rl_weight L_act + critic_weight L_cri + rl_weight beta L_bc (paper s.3.3) of the RL
    actor's output ``cur`` (and, with ``prev``, beta L_bc on frame T-3).

    Returns (the weighted parts ``act``, ``cri``, ``bc``, ``bc_prev``; diagnostics). Reads
    ``rl_method``, ``rl_weight``, ``policy_gradient`` (false: ``act`` weighted 0, the control that
    turns the policy gradient off and keeps beta and every other term), ``beta``, ``pg_estimator``, ``prev_frame_loss``,
    ``critic_on_imagined``, ``imagination_horizon`` (H > 1: ``actor`` re-plans, see :func:`rollout`)
    and what :func:`rollout` and the method read.
    """
    imagination.check_horizon(hp, cur["mu"].shape[1])
    ro, _, diag = rollout(planner, nets, batch, cur, reward_cfg, hp, actor)
    if hp["critic_on_imagined"]:
        if prev is None:
            raise UserError("model.critic_on_imagined needs the RL actor's frame T-3: model.prev_frame_loss true")
        with torch.no_grad():
            ro.imagined = nets.world_model(prev["tokens"].detach(), prev["mu"].detach())
    log_prob = LOG_PROBS[hp["pg_estimator"]]
    bc = L.bc_nll(cur["mu"], cur["sigma"], batch["ego_fut_trajs"], batch["ego_fut_masks"], log_prob)
    bc_prev = (L.bc_nll(prev["mu"], prev["sigma"], batch["ego_fut_trajs_prev"], batch["ego_fut_masks_prev"], log_prob)
               if prev is not None and hp["prev_frame_loss"] else None)
    terms, method_diag, advantage = RL_METHODS[hp["rl_method"]](nets, ro, batch, reward_cfg, hp)
    diag.update(method_diag)
    diag["advantage_abs"] = advantage.abs().mean()
    w = hp["rl_weight"]
    # model.policy_gradient false: the control of issue 31, the actor term off and every other term kept
    w_act = w if hp.get("policy_gradient", True) else 0.0
    parts = {"act": w_act * terms["act"], "cri": terms.get("cri", torch.zeros((), device=ro.actions.device)),
             "bc": w * hp["beta"] * bc}
    if bc_prev is not None:
        parts["bc_prev"] = w * hp["beta"] * bc_prev
    return parts, diag


# ------------------------------------------------------------------------------- one iteration
def training_objective(planner: nn.Module, nets: Nets, strategy: Strategy, batch: dict, step: int,
                       reward_cfg: RewardConfig, hp: Mapping[str, Any]
                       ) -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, dict]]:
    """The active, weighted parts of iteration ``step``: (parts, diagnostics, actor outputs on frame T).

    Parts, in order: ``imi``, ``wm``, ``imi_prev`` (IL side), ``act``, ``cri``, ``bc``, ``bc_prev``
    (RL side); which are on follows the strategy (:mod:`coirl.strategy`). Frame T is encoded once
    for every actor; frame T-3 once, run through each actor that a T-3 term reads.
    """
    il_on, rl_on = strategy.active(step, hp["rl_start_step"])
    outs = planner.perceive_all(batch["img"], batch["lidar2img"], batch["ego_fut_cmd"], batch.get("img_past"),
                                batch.get("ego_his_trajs"))
    wm_owner = strategy.wm_owner(il_on)
    rl_prev = strategy.rl if rl_on and (hp["prev_frame_loss"] or hp["critic_on_imagined"]) else None
    wm_rl = hp["wm_on_rl"] and rl_on and wm_owner is not None and strategy.rl != wm_owner
    prev = planner.perceive_all(batch["img_prev"], batch["lidar2img_prev"], batch["ego_fut_cmd_prev"],
                                batch.get("img_prev_past"), batch.get("ego_his_trajs_prev"),
                                actors=sorted({n for n in (wm_owner, rl_prev, strategy.rl if wm_rl else None)
                                               if n is not None}))
    parts: dict[str, Tensor] = {}
    diag: dict[str, Tensor] = {}
    if il_on:
        parts.update(il_objective(nets.world_model, batch, outs[strategy.il], prev[strategy.il], hp))
    elif wm_owner is not None:
        parts["wm"] = hp["alpha"] * wm_loss(nets.world_model, outs[wm_owner], prev[wm_owner], hp["wm_state_grad"])
    if wm_rl:  # ours (issue 24): the world model also learns the RL actor's tokens, where imagination queries it;
        # the RL actor's tokens and plan enter detached: this term trains the world model only
        rl_prev_detached = {"tokens": prev[strategy.rl]["tokens"].detach(), "mu": prev[strategy.rl]["mu"].detach()}
        parts["wm_rl"] = hp["alpha"] * wm_loss(nets.world_model, outs[strategy.rl], rl_prev_detached, state_grad=False)
    if rl_on:
        rl_parts, diag = rl_objective(planner, nets, batch, outs[strategy.rl], prev.get(rl_prev) if rl_prev else None,
                                      reward_cfg, hp, planner.actors[strategy.rl])
        parts.update(rl_parts)
    for name in prev:  # the world model's one-step error on each actor's own logged transition
        diag[f"wm_error_{name}"] = instruments.world_model_error(nets.world_model, prev[name], outs[name])
    horizon = int(hp.get("imagination_horizon", 1))
    if horizon > 1 and strategy.il in prev:  # issue 31: how the world model's error grows along the IL actor's chain
        il_out = outs[strategy.il]
        ego = planner.ego_input(il_out["frames"], batch.get("ego_his_trajs")) if "frames" in il_out else None
        diag.update(instruments.world_model_drift(nets.world_model, planner.actors[strategy.il], prev[strategy.il],
                                                  il_out, batch["ego_fut_cmd"], horizon, ego))
    return parts, diag, outs
