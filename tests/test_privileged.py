"""model.perception privileged and blind (issue 30): inputs, tokens, frame T-3, training with the paper's configs."""

from __future__ import annotations

import math

import lightning.pytorch as pl
import pytest
import torch

from coirl.config import UserError
from coirl.model.blind import blind_features
from coirl.model.perception import ImageEncoder
from coirl.model.planner import FRAME_KEYS, Planner
from coirl.model.privileged import agent_features
from tests.batch_factory import make_batch
from tests.conftest import cli_args

SMALL = dict(embed_dims=16, num_heads=2, ffn_dims=32, dropout=0.0, queries_per_view=1, n_steps=6)
PREV_KEYS = ("agent_boxes", "agent_fut_boxes", "agent_fut_masks", "agent_cls", "agent_valid", "drivable_bev")


def with_prev(batch: dict) -> dict:
    """``batch`` with frame T's agents and map copied as frame T-3's (the ``_prev`` keys)."""
    return {**batch, **{k + "_prev": batch[k].clone() for k in PREV_KEYS}}


def planner(perception: str, actors: dict | None = None) -> Planner:
    torch.manual_seed(0)
    return Planner(actors or {"il": "none"}, perception=perception, **SMALL).eval()


# ----------------------------------------------------------------------------- inputs
def test_agent_features_by_hand():
    boxes = torch.tensor([[[10.0, 20.0, 4.5, 2.0, math.pi / 2], [-5.0, 0.0, 0.8, 0.6, 0.0]]])
    fut = torch.zeros(1, 2, 6, 5)
    fut[0, 0, 0, :2] = torch.tensor([11.0, 22.0])  # moved (1, 2) m in 0.5 s: (2, 4) m/s
    masks = torch.zeros(1, 2, 6)
    masks[0, 0, 0] = 1.0  # the second agent is gone at the next keyframe: velocity unknown
    f = agent_features(boxes, fut, masks, torch.tensor([[0, 1]]))
    want0 = [0.2, 0.4, math.cos(math.pi / 2), 1.0, 0.9, 0.4, 0.2, 0.4, 1.0, 1.0, 0.0, 0.0]
    want1 = [-0.1, 0.0, 1.0, 0.0, 0.16, 0.12, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    torch.testing.assert_close(f[0], torch.tensor([want0, want1]), atol=1e-6, rtol=0)


def test_blind_features_by_hand():
    his = torch.tensor([[[0.0, 4.0], [0.5, 5.0]]])  # displacements of the last two 0.5 s steps, oldest first
    f = blind_features(his, torch.tensor([[0.0, 1.0, 0.0]]))
    # velocity (1, 10) m/s / 10; acceleration (0.5, 1) m / 0.25 s^2 = (2, 4) m/s^2, / 5
    torch.testing.assert_close(f, torch.tensor([[0.1, 1.0, 0.4, 0.8, 0.0, 1.0, 0.0]]), atol=1e-6, rtol=0)


# ----------------------------------------------------------------------------- tokens
def test_privileged_tokens_ignore_padding_and_order_but_see_agents():
    """A sample's tokens do not change with the batch's padding or the agents' order; they change
    when an agent moves."""
    p = planner("privileged")
    b = make_batch(B=2, A=4, H=8, W=8)
    tok = lambda batch: p.perceive_all(p.frame_inputs(batch), None, batch["ego_fut_cmd"])["il"]["tokens"]  # noqa: E731
    with torch.no_grad():
        ref = tok(b)
        padded = dict(b)
        for k, tail in (("agent_boxes", (5,)), ("agent_fut_boxes", (6, 5)), ("agent_fut_masks", (6,))):
            padded[k] = torch.cat([b[k], 7.0 * torch.ones(2, 3, *tail)], dim=1)  # junk in 3 padding slots
        padded["agent_cls"] = torch.cat([b["agent_cls"], torch.ones(2, 3, dtype=torch.long)], dim=1)
        padded["agent_valid"] = torch.cat([b["agent_valid"], torch.zeros(2, 3, dtype=torch.bool)], dim=1)
        perm = torch.tensor([2, 0, 3, 1])
        shuffled = {**b, **{k: b[k][:, perm] for k in ("agent_boxes", "agent_fut_boxes", "agent_fut_masks",
                                                        "agent_cls", "agent_valid")}}
        moved = dict(b, agent_boxes=b["agent_boxes"].clone())
        moved["agent_boxes"][0, 0, 0] += 3.0
        torch.testing.assert_close(tok(padded), ref, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(tok(shuffled), ref, atol=1e-5, rtol=1e-5)
        diff = (tok(moved) - ref).abs().amax(dim=(1, 2))
    assert diff[0] > 1e-4 and diff[1] < 1e-7  # the moved agent's sample only


def test_blind_planner_reads_only_speed_acceleration_command():
    p = planner("blind")
    b = make_batch(B=2, A=4, H=8, W=8)
    with torch.no_grad():
        ref = p.plan_batch(b)["il"]
        scene = dict(b, agent_boxes=b["agent_boxes"] + 5.0, drivable_bev=~b["drivable_bev"], img=b["img"] + 1.0)
        torch.testing.assert_close(p.plan_batch(scene)["il"], ref, atol=0, rtol=0)
        faster = dict(b, ego_his_trajs=b["ego_his_trajs"] * 1.5)
        assert (p.plan_batch(faster)["il"] - ref).abs().max() > 1e-4


@pytest.mark.parametrize("perception", ["privileged", "blind"])
def test_no_image_backbone_and_frame_t3_reads_prev_keys(perception):
    p = planner(perception)
    assert not any(isinstance(m, ImageEncoder) for m in p.modules())
    assert list(p.encoder.backbone_parameters()) == []
    b = with_prev(make_batch(B=2, A=4, H=8, W=8))
    ob = p.objective_batch(b)
    for k in FRAME_KEYS[perception]:
        assert ob["img"][k] is b[k] and ob["img_prev"][k] is b[f"{k}_prev"]
    with pytest.raises(UserError, match=f"{FRAME_KEYS[perception][0]}_prev"):
        p.frame_inputs({k: v for k, v in b.items() if k != f"{FRAME_KEYS[perception][0]}_prev"}, prev=True)


def test_option_errors():
    with pytest.raises(UserError, match="model.perception"):
        Planner({"il": "none"}, perception="lidar", **SMALL)
    with pytest.raises(UserError, match="data.num_past_frames 0"):
        Planner({"il": "none"}, perception="privileged", num_past_frames=1, **SMALL)
    from coirl.module import CoIRLModule

    with pytest.raises(UserError, match="ppo_lite"):
        CoIRLModule(strategy="decoupled", rl_method="ppo_lite", perception="privileged", **SMALL)


def test_competition_exchanges_the_privileged_tokenizer():
    from types import SimpleNamespace

    from coirl.callbacks.competition import RELEASE_MODULES, Competition, exchange

    p = planner("privileged", {"il": "none", "rl": "inverse"})
    comp = Competition()
    comp.setup(None, SimpleNamespace(actors=p.actors), "fit")
    assert comp.modules[:2] == ["latent.queries", "latent.layers"] and comp.modules[2:5] == list(RELEASE_MODULES[3:])
    comp.setup(None, SimpleNamespace(actors=p.actors), "fit")  # a second setup (fit, then test) adds nothing
    assert len(comp.modules) == len(set(comp.modules))
    il, rl = p.actors["il"], p.actors["rl"]
    assert not torch.equal(il.latent.queries, rl.latent.queries)
    exchange(il, rl, comp.modules, "replace", 0.5)
    for (k, a), b in zip(il.latent.state_dict().items(), rl.latent.state_dict().values()):
        assert torch.equal(a, b), k
    cam = Competition()
    cam.setup(None, SimpleNamespace(actors=planner("cameras", {"il": "none", "rl": "inverse"}).actors), "fit")
    assert cam.modules[:6] == list(RELEASE_MODULES)


# ----------------------------------------------------------------------------- data
def test_dataset_gives_frame_t3_agents_and_map(tiny_world):
    from coirl.datamodules import NuScenesDataModule, check_batch, collate

    ds = NuScenesDataModule(dataroot=str(tiny_world), image_size=(64, 36), image_cache=False).dataset("train")
    a = ds.cache.arrays
    pos = {int(c): k for k, c in enumerate(ds.indices)}
    checked = {True: 0, False: 0}
    for k, i in enumerate(ds.indices):
        j = int(a["prev3_idx"][i])
        s, t3 = ds[k], ds[pos[j]]
        has_prev = bool(a["has_prev"][i])
        assert (j != i) == has_prev
        for key in ("agent_boxes", "agent_fut_boxes", "agent_fut_masks", "agent_cls", "drivable_bev"):
            assert torch.equal(s[f"{key}_prev"], t3[key]), (k, key)
        if has_prev and not torch.equal(s["agent_boxes"], s["agent_boxes_prev"]):
            checked[True] += 1
        checked[False] += not has_prev
        if min(checked.values()) > 0:
            break
    assert min(checked.values()) > 0, checked  # a T-3 that differs from T, and a scene start
    samples = [ds[0], ds[len(ds) - 1]]
    batch = collate(samples)
    check_batch(batch)
    for n, smp in enumerate(samples):
        assert int(batch["agent_valid_prev"][n].sum()) == len(smp["agent_boxes_prev"])


# ----------------------------------------------------------------------------- training
class ParamWatch(pl.Callback):
    """The planner's parameters at the start of training (to tell what the step changed)."""

    def on_train_start(self, trainer, pl_module) -> None:
        self.before = {k: v.detach().clone() for k, v in pl_module.planner.named_parameters()}


@pytest.mark.parametrize("config,perception", [("configs/law.yaml", "privileged"), ("configs/coirl.yaml", "privileged"),
                                               ("configs/law.yaml", "blind")])
def test_paper_config_trains_one_step(config, perception, tiny_world, tmp_path):
    """One step of LAW's / CoIRL-AD's config on the tiny world with ``--model.perception``:
    finite losses, no image backbone, and the step trained the perception's own parameters."""
    from coirl.cli import run

    cli = run(["fit", *cli_args(tiny_world, config, extra=(
        "--model.perception", perception, "--trainer.default_root_dir", str(tmp_path), "--test_after_fit", "false",
        "--trainer.callbacks+=tests.test_privileged.ParamWatch"))])
    m = cli.model
    assert cli.trainer.global_step == 1 and m.planner.perception == perception
    losses = {k: float(v) for k, v in cli.trainer.callback_metrics.items() if k.startswith("train/loss")}
    assert {"train/loss_imi", "train/loss_wm", "train/loss_imi_prev"} <= set(losses)
    if config == "configs/coirl.yaml":
        assert {"train/loss_act", "train/loss_cri", "train/loss_bc"} <= set(losses)
    assert all(math.isfinite(v) for v in losses.values()) and losses["train/loss_wm"] > 0, losses
    assert not any(isinstance(x, ImageEncoder) for x in m.modules())
    assert not any("backbone" in k for k in m.state_dict())
    watch = next(c for c in cli.trainer.callbacks if isinstance(c, ParamWatch))
    after = dict(m.planner.named_parameters())
    changed = {k for k, v in watch.before.items() if not torch.equal(v, after[k])}
    parts = ["actors.il.latent."] + (["encoder.map_cnn.", "encoder.ego_mlp."] if perception == "privileged" else [])
    for part in parts:  # the perception's own parameters took the step
        assert any(k.startswith(part) for k in changed), (part, sorted(changed)[:5])


# ----------------------------------------------------------------------------- coirl sim

SIM_KEYS = ("agent_boxes", "agent_fut_boxes", "agent_fut_masks", "agent_cls", "agent_valid", "drivable_bev",
            "ego_his_trajs", "ego_fut_cmd")


def test_sim_privileged_batch_at_the_logged_pose_is_the_datamodules(tiny_world):
    """A probe that replays the log (the ego on the logged poses, start offset 0, from the first
    keyframe) sees at every tick the DataModule's privileged keys of that keyframe: the same agents
    in the same order, boxes and next-keyframe boxes within 1e-4, masks, classes, padding, the
    same drivable raster, history and command."""
    import numpy as np

    from coirl.datamodules import NuScenesDataModule
    from coirl.datamodules.nuscenes import collate
    from coirl.sim.loop import Inputs, run_scene
    from coirl.sim.planners import Planner as SimPlanner
    from coirl.sim.scenes import load_scene, open_world

    w = open_world(tiny_world)
    name = "scene-0004"  # val, with a pedestrian stepping out
    seen = []

    def probe(ctx):
        seen.append((ctx["t"], ctx["batch"]))
        return ctx["expert_plan"]

    run_scene(load_scene(w, name), SimPlanner("probe", probe, replay=True, needs_privileged=True),
              inputs=Inputs(None, None, str(tiny_world)))
    dm = NuScenesDataModule(dataroot=str(tiny_world), image_size=(48, 28), image_cache=False)
    ds = dm.dataset("val")
    a, meta = dm.cache.arrays, dm.cache.meta
    rows = np.flatnonzero(a["scene_idx"] == meta["scenes"].index(name))
    pos = {int(r): k for k, r in enumerate(ds.indices)}
    assert [t // 5 for t, _ in seen] == list(range(2, 9))
    agents = 0
    for t, b in seen:
        item = collate([ds[pos[int(rows[t // 5])]]])
        for key in ("agent_fut_boxes", "agent_fut_masks"):  # the sim gives the next keyframe only
            item[key] = item[key][:, :, :1]
        for key in SIM_KEYS:
            assert b[key].shape == item[key].shape and b[key].dtype == item[key].dtype, (key, t, b[key].shape)
            if key in ("agent_boxes", "agent_fut_boxes", "ego_his_trajs"):
                torch.testing.assert_close(b[key], item[key], rtol=0, atol=1e-4, msg=f"{key} at step {t}")
            else:
                assert torch.equal(b[key], item[key]), (key, t)
        agents += int(b["agent_valid"].sum())
        assert b["drivable_bev"].any() and not b["drivable_bev"].all()
    assert agents > 0


def test_sim_drives_a_privileged_checkpoint_in_closed_loop(tiny_world, tmp_path, capsys, monkeypatch):
    """``coirl sim --planner model`` on a tiny untrained privileged checkpoint: every tick's plan is
    the module's own ``plan_batch`` on a batch that carries the agents and the drivable area, and
    the scene gets a finite PDMS."""
    import json

    import lightning
    import numpy as np

    import coirl.sim.cli as sim_cli
    from coirl.cli import run
    from tests.test_module import tiny_module

    m = tiny_module(strategy="pure_il", il_mask="none", perception="privileged").eval()
    data = {"dataroot": str(tiny_world), "version": "v1.0-synth", "image_size": [64, 36], "crop_top": 0,
            "num_past_frames": 0, "normalize_mean": [0.485, 0.456, 0.406], "normalize_std": [0.229, 0.224, 0.225]}
    ckpt = tmp_path / "privileged.ckpt"
    torch.save({"state_dict": m.state_dict(), "hyper_parameters": dict(m.hparams), "datamodule_hyper_parameters": data,
                "pytorch-lightning_version": lightning.__version__}, ckpt)
    seen = []
    model_planner = sim_cli.model_planner

    def recording(module):
        p = model_planner(module)
        assert p.needs_privileged and not p.needs_images

        def fn(ctx):
            out = p.fn(ctx)
            seen.append((ctx["batch"], out))
            return out

        return sim_cli.Planner(p.name, fn, p.needs_images, p.replay, p.needs_privileged)

    monkeypatch.setattr(sim_cli, "model_planner", recording)
    out = tmp_path / "sim"
    run(["sim", "--data.dataroot", str(tiny_world), "--num_threads", "1", "--ckpt_path", str(ckpt),
         "--scenes", "scene-0004", "--out", str(out), "--no-gif"])
    assert "privileged" in capsys.readouterr().out
    rec = json.loads((out / "scene-0004.json").read_text())
    assert len(seen) == len(rec["ticks"]) == 7
    for batch, plan in seen:
        assert "img" not in batch and batch["agent_valid"].any() and batch["drivable_bev"].any()
        with torch.no_grad():
            direct = m.planner.plan_batch(batch)["il"][0].double().numpy()
        np.testing.assert_allclose(plan, direct, rtol=0, atol=1e-6)
    assert math.isfinite(rec["metrics"]["pdms"]) and 0.0 <= rec["metrics"]["pdms"] <= 1.0
