"""Competition, EMA critic and causal-mask callbacks on scripted inputs (exact weights)."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from coirl.callbacks import CausalMask, Competition, EMACritic
from coirl.callbacks.competition import RELEASE_MODULES, decide, exchanged_tensors
from coirl.callbacks.ema_critic import ema_update
from coirl.model import Actor, Critic

SMALL = dict(embed_dims=16, num_heads=2, ffn_dims=32, dropout=0.0, latent=dict(embed_dims=16, num_heads=2, ffn_dims=32,
             dropout=0.0, queries_per_view=1, depth_bins=4), mask="inverse")


class FakeModule(nn.Module):
    """The callbacks' surface of CoIRLModule: actors, critic, reference_critic, log_dict."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.actors = nn.ModuleDict({"il": Actor(**SMALL), "rl": Actor(**SMALL)})
        self.critic = Critic(embed_dims=16, num_heads=2, ffn_dims=32, dropout=0.0)
        self.reference_critic = copy.deepcopy(self.critic)
        self.hparams = {"strategy": "decoupled"}
        self.logged: dict = {}

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    def log_dict(self, d, **kw) -> None:
        self.logged.update(d)


def _snapshot(actor: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in actor.state_dict().items()}


def _exchanged_keys(actor: nn.Module) -> set[str]:
    ids = {id(t) for name in RELEASE_MODULES for t in exchanged_tensors(actor, name)}
    return {k for k, v in actor.state_dict(keep_vars=True).items() if id(v) in ids}


@pytest.mark.parametrize(
    "s_il, s_rl, action, winner",
    [(5.0, 5.5, "keep", None), (8.0, 3.0, "merge", "il"), (3.0, 8.0, "merge", "rl"), (0.0, 20.0, "replace", "rl"),
     (12.0, 1.0, "replace", "il")],
)
def test_competition_branches_exact_weights(s_il, s_rl, action, winner):
    m = FakeModule()
    comp = Competition(every_n_steps=1, min_gap=1.0, max_gap=10.0, p=0.5)
    comp.setup(None, m, "fit")
    before = {n: _snapshot(a) for n, a in m.actors.items()}
    comp.acc = {"il": s_il, "rl": s_rl}
    got = comp.compare(None, m)
    assert got == (action, winner)
    exch = _exchanged_keys(m.actors["il"])
    assert any("stochastic_head" in k for k in before["il"]) and not any("stochastic_head" in k for k in exch)
    assert not any("waypoint_attn" in k for k in exch)
    for name, actor in m.actors.items():
        after = actor.state_dict()
        for k, v in after.items():
            if winner is None or name == winner or k not in exch:
                assert torch.equal(v, before[name][k]), (name, k)
            elif action == "merge":
                expect = before[name][k] * 0.5 + before[winner][k] * 0.5
                assert torch.allclose(v, expect, atol=0, rtol=1e-6), k
            else:
                assert torch.equal(v, before[winner][k]), k
    assert comp.wins == {"il": int(winner == "il"), "rl": int(winner == "rl")}
    assert comp.acc == {"il": 0.0, "rl": 0.0}
    last = comp.history[-1]
    assert (last["score_il"], last["score_rl"], last["action"], last["winner"]) == (s_il, s_rl, action, winner)


def test_competition_exchanges_the_motion_embedding_with_the_waypoint_queries():
    """Actors with an ego / camera-motion embedding (``ego_embed``, added to the waypoint
    queries): the default set exchanges it too, an explicit ``modules`` list is kept as given."""
    torch.manual_seed(0)
    m = FakeModule()
    m.actors = nn.ModuleDict({n: Actor(**SMALL, ego_status_dims=7) for n in ("il", "rl")})
    comp = Competition(every_n_steps=1, min_gap=1.0, max_gap=10.0)
    comp.setup(None, m, "fit")
    assert comp.modules == [*RELEASE_MODULES, "ego_embed"]
    comp.setup(None, m, "fit")  # a second setup (fit then test) does not add it twice
    assert comp.modules.count("ego_embed") == 1
    rl_embed = _snapshot(m.actors["rl"].ego_embed)
    comp.acc = {"il": 0.0, "rl": 20.0}
    assert comp.compare(None, m) == ("replace", "rl")
    for k, v in m.actors["il"].ego_embed.state_dict().items():
        assert torch.equal(v, rl_embed[k]), k
    explicit = Competition(modules=list(RELEASE_MODULES))
    explicit.setup(None, m, "fit")
    assert explicit.modules == list(RELEASE_MODULES)
    plain = Competition()
    plain.setup(None, FakeModule(), "fit")  # camera-only actors (the paper's): the release's set
    assert plain.modules == list(RELEASE_MODULES)


def test_decide_thresholds_are_inclusive():
    assert decide(2.0, 1.0, 1.0, 10.0) == ("keep", None)
    assert decide(11.0, 1.0, 1.0, 10.0) == ("replace", "il")
    assert decide(1.0, 1.5 + 1e-9 + 1.0, 1.0, 10.0) == ("merge", "rl")


def test_competition_unknown_module_is_clear_error():
    m = FakeModule()
    comp = Competition(modules=["planning_head", "no_such_module"])
    with pytest.raises(ValueError, match="no_such_module"):
        comp.setup(None, m, "fit")


@pytest.mark.parametrize("mode, one_actor, compares, exchanges", [
    ("exchange", False, True, True), ("observe", False, True, False), ("disabled", False, False, False),
    ("exchange", True, False, False)])
def test_competition_modes_and_single_actor_modules(mode, one_actor, compares, exchanges):
    """exchange acts; observe scores, decides and logs but leaves both actors as they are; disabled
    and a module with one actor (LAW) do nothing."""
    from tests.batch_factory import make_batch

    m = HoldoutModule()
    if one_actor:
        del m.actors["rl"]
    trainer = FakeTrainer([], m)
    comp = Competition(every_n_steps=1, min_gap=0.0, max_gap=1e-9, mode=mode)  # any gap replaces
    comp.setup(trainer, m, "fit")
    b = make_batch(B=2, seed=6)
    before = {n: _snapshot(a) for n, a in m.actors.items()}
    trainer.global_step = 1
    plans = {"il": b["ego_fut_trajs"], "rl": b["ego_fut_trajs"] + 1.0}
    comp.on_train_batch_end(trainer, m, {"plans": plans}, b, 0)
    assert comp.comparisons == int(compares) and bool(m.logged) == compares
    if compares:
        assert comp.history[-1]["action"] == "replace" and comp.history[-1]["winner"] == "il"
        assert comp.wins == {"il": 1, "rl": 0} and m.logged["competition/score_gap"] > 0
    changed = any(not torch.equal(v, before["rl"][k]) for k, v in m.actors["rl"].state_dict().items()) \
        if "rl" in m.actors else False
    assert changed == exchanges
    with pytest.raises(ValueError, match="Competition.mode"):
        Competition(mode="off")


def test_competition_state_roundtrip():
    c = Competition()
    c.acc, c.wins, c.comparisons = {"il": 1.5, "rl": 2.0}, {"il": 3, "rl": 1}, 4
    d = Competition()
    d.load_state_dict(c.state_dict())
    assert (d.acc, d.wins, d.comparisons) == (c.acc, c.wins, c.comparisons)


def test_ema_critic_update_exact():
    m = FakeModule()
    with torch.no_grad():
        for p in m.critic.parameters():
            p.add_(1.0)
    ref0 = [p.clone() for p in m.reference_critic.parameters()]
    cb = EMACritic(decay=0.9)
    cb.on_train_batch_end(None, m, None, None, 0)
    for r0, r, c in zip(ref0, m.reference_critic.parameters(), m.critic.parameters()):
        assert torch.allclose(r, 0.9 * r0 + 0.1 * c, rtol=1e-6, atol=1e-7)
    assert cb.updates == 1 and cb.state_dict()["updates"] == 1


def test_ema_update_decay_zero_copies():
    a, b = nn.Linear(3, 3), nn.Linear(3, 3)
    ema_update(a, b, 0.0)
    assert torch.equal(a.weight, b.weight)


def test_causal_mask_sets_masks_and_hparams():
    m = FakeModule()
    CausalMask(il="ar", rl="none").setup(None, m, "fit")
    assert m.actors["il"].mask == "ar" and m.actors["rl"].mask == "none"
    assert m.hparams["il_mask"] == "ar"
    with pytest.raises(ValueError, match="one of"):
        CausalMask(il="sideways")


class HoldoutModule(FakeModule):
    """FakeModule that plans: the IL actor the expert plan, the RL actor the expert plan
    plus 1 m lateral per step; records the train/eval mode it planned in."""

    def __init__(self) -> None:
        super().__init__()
        from coirl.rewards import RewardConfig

        self.reward_cfg = RewardConfig()
        self.modes: list[bool] = []
        self.planner = FakePlanner(self)


class FakePlanner:
    """The planner's ``plan_batch``: each actor's plan, recording the module's train/eval mode."""

    def __init__(self, module: HoldoutModule) -> None:
        self.module = module

    def plan_batch(self, batch: dict) -> dict:
        plans = {}
        for actor in self.module.actors:
            self.module.modes.append(self.module.training)
            mu = batch["ego_fut_trajs"].clone()
            if actor == "rl":
                mu[..., 0] += 1.0
            plans[actor] = mu
        return plans


class FakeTrainer:
    def __init__(self, batches, module) -> None:
        from contextlib import nullcontext
        from types import SimpleNamespace

        def loader(rank, world):
            for b in batches:
                module._batch = b
                yield b

        self.datamodule = SimpleNamespace(holdout_dataloader=loader, hparams={"holdout_scenes": 1})
        self.strategy = SimpleNamespace(precision_plugin=SimpleNamespace(forward_context=nullcontext))
        self.global_rank, self.world_size, self.global_step = 0, 1, 0

    def log_dir(self):
        return None


def test_competition_holdout_scores_in_eval_mode_and_ignore_training_batches():
    from coirl.callbacks.competition_score import competition_score
    from tests.batch_factory import make_batch

    m = HoldoutModule()
    batches = [make_batch(B=3, seed=1), make_batch(B=2, seed=2)]
    trainer = FakeTrainer(batches, m)
    comp = Competition(every_n_steps=50, min_gap=0.0, max_gap=1e9, p=0.5, score_on="holdout", measure_exchange=True)
    comp.setup(trainer, m, "fit")
    m.train()
    before = {n: _snapshot(a) for n, a in m.actors.items()}
    # training batches where the RL actor's plan is perfect and the IL actor's is 5 m off:
    # a train-batch competition would make the RL actor win; the held-out one must not
    train_batch = make_batch(B=2, seed=3)
    bad = train_batch["ego_fut_trajs"] + 5.0
    trainer.global_step = 49
    comp.on_train_batch_end(trainer, m, {"plans": {"il": bad, "rl": train_batch["ego_fut_trajs"]}}, train_batch, 0)
    assert comp.comparisons == 0 and comp.acc == {"il": 0.0, "rl": 0.0} and m.modes == []
    trainer.global_step = 50
    comp.on_train_batch_end(trainer, m, {"plans": {"il": bad, "rl": train_batch["ego_fut_trajs"]}}, train_batch, 0)
    assert m.modes == [False] * 8 and m.training  # eval while scoring (before and after the merge), train mode restored
    expect = {}
    for name, shift in (("il", 0.0), ("rl", 1.0)):
        tot = 0.0
        for b in batches:
            mu = b["ego_fut_trajs"].clone()
            mu[..., 0] += shift
            tot += float(competition_score(mu, b, m.reward_cfg).sum())
        expect[name] = 50 * tot / 5
    last = comp.history[-1]
    assert last["score_il"] == pytest.approx(expect["il"], rel=1e-6)
    assert last["score_rl"] == pytest.approx(expect["rl"], rel=1e-6)
    assert expect["il"] > expect["rl"] and (last["action"], last["winner"]) == ("merge", "il")
    assert comp.wins == {"il": 1, "rl": 0}
    for k, v in m.actors["il"].state_dict().items():  # the winner is untouched
        assert torch.equal(v, before["il"][k]), k
    assert last["exchanged"]  # what the exchange does to the scores: test_competition_measures_the_exchanged_weights


class PlannerModule(nn.Module):
    """The competition's surface of CoIRLModule around a real tiny :class:`~coirl.model.planner.Planner`:
    two camera actors with their own random weights and mask ``"none"``, so that an actor's mean
    plan reads only the shared encoder, the exchanged modules and its ``anchor`` (set to 3.5 m
    forward per step in both, where the release score tells the actors apart)."""

    def __init__(self) -> None:
        super().__init__()
        from coirl.model.planner import Planner
        from coirl.rewards import RewardConfig

        torch.manual_seed(0)
        self.planner = Planner({"il": "none", "rl": "none"}, stochastic=("rl",), backbone="small_cnn",
                               small_cnn_channels=(8, 16), embed_dims=16, num_heads=2, ffn_dims=32, dropout=0.0,
                               queries_per_view=1, depth_bins=4)
        self.actors = self.planner.actors
        with torch.no_grad():
            for actor in self.actors.values():
                actor.anchor[..., 1] = 3.5
        self.reward_cfg = RewardConfig()
        self.hparams = {"strategy": "decoupled"}
        self.logged: dict = {}

    device = FakeModule.device
    log_dict = FakeModule.log_dict


def _heldout_score(planner: nn.Module, actor: str, batches: list[dict], k: int) -> float:
    """``k`` x the mean over the held-out samples of the release score of ``actor``'s mean plan,
    the actor run directly (not through the callback)."""
    from coirl.callbacks.competition_score import competition_score

    total, n = 0.0, 0
    with torch.no_grad():
        for b in batches:
            mu = planner.perceive_all(b["img"], b["lidar2img"], b["ego_fut_cmd"], actors=[actor])[actor]["mu"]
            total += float(competition_score(mu, b, kind="release").sum())
            n += mu.shape[0]
    return k * total / n


@pytest.mark.parametrize("max_gap, action", [(1e-6, "replace"), (1e9, "merge")])
def test_competition_measures_the_exchanged_weights(max_gap, action):
    """Real actors, a real exchange: the held-out scores after it (``measure_exchange``) are those
    of the exchanged weights, computed here by exchanging a copy of the planner by hand. After a
    replacement the loser plans as the winner did, so it scores the winner's score, not its own."""
    from tests.batch_factory import make_batch

    m = PlannerModule().train()
    batches = [make_batch(B=3, seed=11), make_batch(B=2, seed=12)]
    k = 10
    before = {name: _heldout_score(m.planner.eval(), name, batches, k) for name in ("il", "rl")}
    m.train()
    winner = max(before, key=before.get)
    loser = "rl" if winner == "il" else "il"
    assert abs(before[winner] - before[loser]) > 0.02 * k  # the actors plan differently
    # the expected loser: the release's modules of the winner copied (replace) or averaged (merge) into it
    expected = copy.deepcopy(m.planner)
    win_sd, lose_sd = m.actors[winner].state_dict(), m.actors[loser].state_dict()
    swapped = {key: (win_sd[key] if action == "replace" else 0.5 * lose_sd[key] + 0.5 * win_sd[key])
               for key in lose_sd if key.split(".")[0] in {"waypoint_queries", "waypoint_decoder", "planning_head"}
               or key.startswith(("latent.view_queries", "latent.view_decoders.", "latent.position_encoder."))}
    assert any(key.startswith("latent.") for key in swapped) and "waypoint_queries" in swapped
    expected.actors[loser].load_state_dict({**lose_sd, **swapped})
    after = {winner: before[winner], loser: _heldout_score(expected.eval(), loser, batches, k)}

    trainer = FakeTrainer(batches, m)
    comp = Competition(every_n_steps=k, min_gap=0.0, max_gap=max_gap, p=0.5, score_on="holdout", measure_exchange=True)
    comp.setup(trainer, m, "fit")
    trainer.global_step = k
    comp.on_train_batch_end(trainer, m, {"plans": {}}, batches[0], 0)
    row = comp.history[-1]
    assert (row["action"], row["winner"], row["exchanged"]) == (action, winner, True)
    assert (row["score_il"], row["score_rl"]) == (pytest.approx(before["il"], rel=1e-6), pytest.approx(before["rl"], rel=1e-6))
    assert row[f"score_{winner}_after"] == pytest.approx(after[winner], rel=1e-6)
    assert row[f"score_{loser}_after"] == pytest.approx(after[loser], rel=1e-6)
    assert row[f"score_{loser}_after"] != pytest.approx(before[loser], rel=1e-3)  # the exchange moved the loser's score
    if action == "replace":
        assert row[f"score_{loser}_after"] == pytest.approx(before[winner], rel=1e-6)


def test_competition_holdout_needs_holdout_scenes():
    from types import SimpleNamespace

    m = FakeModule()
    trainer = SimpleNamespace(datamodule=SimpleNamespace(holdout_dataloader=None, hparams={"holdout_scenes": 0}))
    with pytest.raises(ValueError, match="holdout_scenes"):
        Competition(score_on="holdout").setup(trainer, m, "fit")
    with pytest.raises(ValueError, match="score_on"):
        Competition(score_on="val")


def test_competition_sums_batch_means_of_the_release_score_and_scales_the_gaps():
    from coirl.callbacks.competition_score import competition_score
    from tests.batch_factory import make_batch

    m = HoldoutModule()
    trainer = FakeTrainer([], m)
    batches = [make_batch(B=3, seed=4), make_batch(B=2, seed=5)]
    plans = [{"il": b["ego_fut_trajs"], "rl": b["ego_fut_trajs"] + torch.tensor([1.0, 0.0])} for b in batches]
    expect = {name: sum(float(competition_score(p[name], b, kind="release").mean()) for p, b in zip(plans, batches))
              for name in ("il", "rl")}
    assert expect["il"] == pytest.approx(2.0)  # the expert's own plan: 1 per sample, summed over 2 iterations
    gap = expect["il"] - expect["rl"]  # 2 (1 - exp(-1)) = 1.26 where the RL plan collides nowhere
    assert 1.0 < gap < 2.0
    for scale, action in ((None, "merge"), (0.5, "replace")):  # thresholds 1 / 2, or 0.5 / 1
        comp = Competition(every_n_steps=2, min_gap=1.0, max_gap=2.0, gap_scale=scale)
        comp.setup(trainer, m, "fit")
        for step, (p, b) in enumerate(zip(plans, batches), start=1):
            trainer.global_step = step
            comp.on_train_batch_end(trainer, m, {"plans": p}, b, step - 1)
        last = comp.history[-1]
        assert (last["score_il"], last["score_rl"]) == (pytest.approx(expect["il"]), pytest.approx(expect["rl"]))
        assert (last["action"], last["winner"]) == (action, "il")


def test_competition_score_options_and_warning():
    assert Competition().score == "release" and Competition().collision_protocol == "raster"
    with pytest.warns(UserWarning, match="gap_scale"):
        Competition(score="l2")
    with pytest.raises(ValueError, match="gap_scale"):
        Competition(gap_scale=0.0)
    with pytest.raises(ValueError, match="collision_protocol"):
        Competition(collision_protocol="fcl")
    with pytest.raises(ValueError, match="score"):
        Competition(score="col")


@pytest.mark.parametrize("config, min_gap, max_gap", [
    ("configs/coirl.yaml", 1.0, 10.0),
    ("configs/ablations/coirl_wo_wm.yaml", 1.0, 10.0),
    ("configs/ablations/cross_city_coirl.yaml", 1.0, 10.0),
    ("configs/experiments/competition_every50.yaml", 0.5, 5.0),
])
def test_paper_configs_compete_on_the_release_score(config, min_gap, max_gap):
    from tests.conftest import composed_config

    args = composed_config(config)["competition"]
    assert args["score"] == "release" and args["mode"] == "exchange"
    assert args["min_gap"] * (args["gap_scale"] or 1.0) == min_gap
    assert args["max_gap"] * (args["gap_scale"] or 1.0) == max_gap
