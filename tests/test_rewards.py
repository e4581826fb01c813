"""Reward terms (paper section 3.3) and the competition score built on them (paper section 3.4)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
import torch

from coirl.callbacks.competition_score import competition_score
from coirl.rewards import RewardConfig, compute_rewards

PI2 = math.pi / 2


def _batch(expert: torch.Tensor, agents: torch.Tensor | None = None, masks: torch.Tensor | None = None) -> dict:
    """Batch from expert displacements ``[B, n, 2]`` and agent future boxes ``[B, A, n, 5]``."""
    b, n, _ = expert.shape
    if agents is None:
        agents = torch.tensor([40.0, 40.0, 1.0, 1.0, 0.0]).expand(b, 1, n, 5).clone()
    a = agents.shape[1]
    return {
        "ego_fut_trajs": expert,
        "ego_fut_masks": torch.ones(b, n) if masks is None else masks,
        "agent_fut_boxes": agents,
        "agent_fut_masks": torch.ones(b, a, n),
        "agent_valid": torch.ones(b, a, dtype=torch.bool),
        "agent_cls": torch.zeros(b, a, dtype=torch.long),  # vehicles
        "agent_eval_mask": torch.ones(b, a, dtype=torch.bool),
        "fut_valid_flag": torch.ones(b, dtype=torch.bool) if masks is None else (masks > 0).all(dim=-1),
        "drivable_bev": torch.ones(b, 200, 200, dtype=torch.bool),
    }


def _random_batch(g: torch.Generator, b: int = 2, a: int = 16, n: int = 6) -> dict:
    expert = torch.stack([torch.randn(b, n, generator=g) * 0.3, 1.0 + torch.rand(b, n, generator=g) * 3], -1)
    agents = torch.stack(
        [
            torch.rand(b, a, n, generator=g) * 16 - 8,
            torch.rand(b, a, n, generator=g) * 30 - 5,
            torch.rand(b, a, n, generator=g) * 4 + 0.5,
            torch.rand(b, a, n, generator=g) * 1.5 + 0.5,
            torch.rand(b, a, n, generator=g) * 2 * math.pi,
        ],
        -1,
    )
    batch = _batch(expert, agents)
    batch["agent_fut_masks"] = (torch.rand(b, a, n, generator=g) < 0.8).float()
    batch["agent_valid"] = torch.rand(b, a, generator=g) < 0.9
    return batch


def test_shapes_and_keys():
    g = torch.Generator().manual_seed(0)
    batch = _random_batch(g)
    traj = torch.randn(2, 192, 6, 2, generator=g)
    out = compute_rewards(traj, batch, RewardConfig(range_box=True))
    assert set(out) == {"reward", "imitation", "collision", "map", "range"}
    assert all(v.shape == (2, 192, 6) for v in out.values())
    prod = out["imitation"] * out["collision"] * out["map"] * out["range"]
    assert torch.allclose(out["reward"], prod)
    assert set(compute_rewards(traj, batch, RewardConfig(collision=False, map=False))) == {"reward", "imitation"}


def test_imitation_on_positions_vs_displacements():
    expert = torch.tensor([[[0.0, 1.0]] * 6])
    plan = expert.clone()[:, None]
    plan[0, 0, 0, 0] = 0.5  # a 0.5 m lateral error at the first step only
    cfg = dict(collision=False, map=False)
    pos = compute_rewards(plan, _batch(expert), RewardConfig(imitation_on="position", **cfg))["imitation"][0, 0]
    disp = compute_rewards(plan, _batch(expert), RewardConfig(imitation_on="displacement", **cfg))["imitation"][0, 0]
    e = math.exp(-0.5)
    assert torch.allclose(pos, torch.full((6,), e))  # the offset persists in cumulative positions
    assert torch.allclose(disp, torch.tensor([e, 1, 1, 1, 1, 1]))


def test_range_box_option():
    expert = torch.tensor([[[0.0, 1.0]] * 6])
    plan = torch.zeros(1, 3, 6, 2)
    plan[:, :, :, 1] = 1.0
    plan[0, 1, 3, 0] = 16.0  # leaves |x| <= 15 at step 4 (within the first 4)
    plan[0, 2, 4, 0] = 16.0  # leaves at step 5 (after the first 4): still in range
    cfg = RewardConfig(imitation=False, collision=False, map=False, range_box=True)
    r = compute_rewards(plan, _batch(expert), cfg)
    assert r["range"][0].tolist() == [[1.0] * 6, [0.0] * 6, [1.0] * 6]
    assert r["reward"][0].tolist() == [[1.0] * 6, [0.0] * 6, [1.0] * 6]
    far = plan.clone()
    far[0, 0, 0, 1] = 31.0  # |y| > 30
    assert compute_rewards(far, _batch(expert), cfg)["range"][0, 0].tolist() == [0.0] * 6


def test_expert_mask_masks_reward():
    expert = torch.tensor([[[0.0, 1.0]] * 6])
    masks = torch.tensor([[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]])
    out = compute_rewards(expert[:, None].clone(), _batch(expert, masks=masks), RewardConfig())
    assert out["reward"][0, 0].tolist() == [1.0, 1.0, 1.0, 1.0, 0.0, 0.0]
    assert out["imitation"][0, 0].tolist() == [1.0] * 6  # terms are unmasked


def test_ignore_expert_collisions():
    expert = torch.tensor([[[0.0, 1.0]] * 6])  # the expert drives forward 1 m per step
    agent = torch.tensor([0.0, 6.5, 4.0, 1.8, -PI2])  # a car ahead: the expert's box (front at t + 2.542) hits it from step 2
    batch = _batch(expert, agent.expand(1, 1, 6, 5).clone())
    plan = torch.zeros(1, 2, 6, 2)
    plan[0, 0] = expert[0]  # follows the expert
    plan[0, 1, :, 0] = 5.0  # swerves far right at step 1: never collides
    base = dict(imitation=False, map=False)
    on = compute_rewards(plan, batch, RewardConfig(ignore_expert_collisions=True, **base))["collision"][0]
    off = compute_rewards(plan, batch, RewardConfig(ignore_expert_collisions=False, **base))["collision"][0]
    # step 1: front 3.542 < rear 4.5 -> free; steps 2..6 collide for the expert too
    assert off[0].tolist() == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert on[0].tolist() == [1.0] * 6
    assert on[1].tolist() == [1.0] * 6 and off[1].tolist() == [1.0] * 6


def test_invalid_and_masked_agents_ignored():
    expert = torch.tensor([[[0.0, 1.0]] * 6])
    agent = torch.tensor([0.0, 4.0, 1.0, 1.0, 0.0]).expand(1, 2, 6, 5).clone()
    batch = _batch(torch.zeros(1, 6, 2), agent)
    batch["agent_valid"] = torch.tensor([[False, True]])
    batch["agent_fut_masks"] = torch.tensor([[[1.0] * 6, [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]]])
    cfg = RewardConfig(imitation=False, map=False)
    r = compute_rewards(expert[:, None].clone(), batch, cfg)["collision"][0, 0]
    # the valid agent exists only at step 3; the ego (y = 3, box y in [1.458, 5.542]) overlaps it there,
    # the expert standing at the origin (box y up to 2.542) does not
    assert r.tolist() == [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]


def test_fcl_backend_matches_torch():
    g = torch.Generator().manual_seed(7)
    batch = _random_batch(g, b=2, a=12)
    traj = torch.stack([torch.randn(2, 24, 6, generator=g), 1 + 2 * torch.rand(2, 24, 6, generator=g)], -1)
    for box in ("oriented", "metric"):
        t = compute_rewards(traj, batch, RewardConfig(imitation=False, map=False, collision_box=box))["collision"]
        f = compute_rewards(traj, batch, RewardConfig(imitation=False, map=False, collision_box=box, backend="fcl"))["collision"]
        assert 0.0 < t.mean().item() < 1.0
        assert torch.equal(t, f)


def test_competition_score_kinds():
    expert = torch.tensor([[[0.0, 1.0]] * 6] * 2)
    agent = torch.tensor([40.0, 40.0, 1.0, 1.0, 0.0]).expand(2, 1, 6, 5).clone()
    agent[1] = torch.tensor([2.5, 6.0, 2.0, 2.0, 0.0])  # sample 1: an agent right of the path, y in [5, 7]
    batch = _batch(expert, agent, masks=torch.tensor([[1.0] * 6, [1.0] * 4 + [0.0] * 2]))
    plan = expert.clone()
    plan[:, 0, 0] = 1.0  # 1 m lateral offset at step 1, then parallel; sample 1 then hits the agent at steps 3, 4
    cfg = RewardConfig(map=False)
    reward = competition_score(plan, batch, cfg, kind="reward")
    release = competition_score(plan, batch, cfg, kind="release")
    e = math.exp(-1.0)
    assert torch.allclose(reward, torch.tensor([e, e * 2 / 4]), atol=1e-6)
    # release: the mean over all 6 steps, masked ones 0; sample 1 lacks steps 5, 6 (not fut_valid): no collision check
    assert torch.allclose(release, torch.tensor([(e + 5) / 6, (e + 3) / 6]), atol=1e-6)
    # l2: minus the mean position error over valid steps, collisions do not count
    assert torch.allclose(competition_score(plan, batch, cfg, kind="l2"), torch.tensor([-1.0, -1.0]), atol=1e-6)
    drift = expert.clone()
    drift[..., 0] = 1.0  # position errors 1, 2, ..., 6 m
    assert torch.allclose(competition_score(drift, batch, cfg, kind="l2"), torch.tensor([-3.5, -2.5]), atol=1e-6)
    with pytest.raises(ValueError, match="'l2'"):
        competition_score(plan, batch, cfg, kind="col")


def _release_batch(agent_cls: int = 0) -> dict:
    """Expert 1 m/step ahead; an agent right of the path at y in [5, 7] (x in [1.5, 3.5])."""
    expert = torch.tensor([[[0.0, 1.0]] * 6])
    batch = _batch(expert, torch.tensor([2.5, 6.0, 2.0, 2.0, 0.0]).expand(1, 1, 6, 5).clone())
    batch["agent_cls"][:] = agent_cls
    return batch


@pytest.mark.parametrize("protocol", ["raster", "exact"])
def test_release_score_collision_as_the_release(protocol):
    plan = torch.tensor([[[0.0, 1.0]] * 6])
    plan[:, 0, 0] = 1.0  # 1 m to the right from step 1: the ego box reaches the agent at steps 3-5
    e = math.exp(-1.0)
    free = (e + 5) / 6
    assert competition_score(plan, _release_batch(), kind="release", collision_protocol=protocol).item() == 0.0
    # barriers and cones (AGENT_OTHER) do not count, nor agents outside the metric's set
    other = competition_score(plan, _release_batch(agent_cls=2), kind="release", collision_protocol=protocol)
    assert other.item() == pytest.approx(free, abs=1e-6)
    outside = _release_batch()
    outside["agent_eval_mask"][:] = False
    assert competition_score(plan, outside, kind="release", collision_protocol=protocol).item() == pytest.approx(free, abs=1e-6)
    # steps where the expert collides too are exempt: an expert that also drives at x = 1
    same = _release_batch()
    same["ego_fut_trajs"] = plan.clone()
    assert competition_score(plan, same, kind="release", collision_protocol=protocol).item() == pytest.approx(1.0)
    # the reward's configuration plays no part in the release score
    cfg = RewardConfig(collision=False, collision_agents="all")
    assert competition_score(plan, _release_batch(), cfg, kind="release", collision_protocol=protocol).item() == 0.0


def test_collision_agents_option():
    expert = torch.tensor([[[5.0, 0.0]] + [[0.0, 0.0]] * 5])  # the expert leaves sideways: it never collides
    agents = torch.tensor([0.0, 4.0, 1.0, 1.0, 0.0]).expand(1, 3, 6, 5).clone()
    batch = _batch(expert, agents)
    batch["agent_cls"] = torch.tensor([[2, 1, 0]])  # a cone, a pedestrian, a car at the same spot, one per step below
    batch["agent_fut_masks"] = torch.tensor([[[1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0, 0]]])
    batch["agent_eval_mask"] = torch.tensor([[True, True, False]])  # the car is outside the metric's set
    plan = torch.zeros(1, 1, 6, 2)
    plan[0, 0, 0, 1] = 3.0  # the plan stops at y = 3: its box (y in [1.46, 5.54]) overlaps the spot at every step

    def collision(agents: str) -> list[float]:
        cfg = RewardConfig(imitation=False, map=False, collision_agents=agents)
        return compute_rewards(plan, batch, cfg)["collision"][0, 0, :3].tolist()

    assert collision("metric") == [1.0, 0.0, 1.0]
    assert collision("vehicle_human") == [1.0, 0.0, 0.0]
    assert collision("all") == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="collision_agents"):
        RewardConfig(collision_agents="vehicles")


def test_bad_config_and_batch_errors():
    with pytest.raises(ValueError, match="imitation_on"):
        RewardConfig(imitation_on="actions")
    with pytest.raises(ValueError, match="backend"):
        RewardConfig(backend="cuda")
    with pytest.raises(KeyError, match="drivable_bev"):
        b = _batch(torch.zeros(1, 6, 2))
        del b["drivable_bev"]
        compute_rewards(torch.zeros(1, 2, 6, 2), b, RewardConfig())
    with pytest.raises(ValueError, match="traj"):
        compute_rewards(torch.zeros(1, 6, 2), _batch(torch.zeros(1, 6, 2)), RewardConfig())


def test_paper_config_reward_is_the_release_behaviour():
    import yaml

    from tests.conftest import REPO

    cfg = RewardConfig(**yaml.safe_load((REPO / "configs/coirl.yaml").read_text())["model"]["reward"])
    assert (cfg.collision_agents, cfg.ignore_expert_collisions, cfg.ignore_expert_off_road) == ("metric", True, True)
    assert (RewardConfig().collision_agents, RewardConfig().ignore_expert_off_road) == ("metric", True)


def test_rewards_and_metrics_do_not_import_each_other():
    """The competition score, which needs both, lives in coirl.callbacks: neither package loads the other.

    One fresh interpreter for both (a Python start with torch and lightning is most of the cost):
    it imports each package with no ``coirl`` module loaded, dropping every ``coirl`` module from
    ``sys.modules`` in between, so the second import runs all of its ``coirl`` imports afresh
    (only third-party modules stay loaded, and they import no ``coirl`` module)."""
    code = ("import sys, importlib, json\n"
            "seen = {}\n"
            "for mod in sys.argv[1:]:\n"
            "    assert not [m for m in sys.modules if m == 'coirl' or m.startswith('coirl.')]\n"
            "    importlib.import_module(mod)\n"
            "    seen[mod] = sorted({m.split('.')[1] for m in sys.modules if m.startswith('coirl.')})\n"
            "    for m in [m for m in sys.modules if m == 'coirl' or m.startswith('coirl.')]:\n"
            "        del sys.modules[m]\n"
            "print(json.dumps(seen))\n")
    pairs = (("coirl.rewards", "metrics"), ("coirl.metrics", "rewards"))
    out = subprocess.run([sys.executable, "-c", code, *(mod for mod, _ in pairs)], capture_output=True, text=True,
                         check=True).stdout
    seen = json.loads(out)
    assert list(seen) == [mod for mod, _ in pairs], out
    for mod, other in pairs:
        assert "geometry" in seen[mod] and other not in seen[mod], (mod, seen[mod])
        assert mod.split(".")[1] in seen[mod], (mod, seen[mod])
