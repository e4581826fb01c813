"""coirl sim: closed-loop evaluation in the synthetic world (coirl/sim, docs/closed_loop.md).

On the tiny world of conftest.py (8 scenes x 10 keyframes, 64 x 36 cameras): the expert replays
perfectly on every scene, the tracker follows straight and curved plans within stated
tolerances and keeps its limits, the simulator's batch at the logged pose is the DataModule's,
reactive agents stop for a stopped ego, and the command line's outputs and errors.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from coirl.cli import run
from coirl.datamodules.synth.frames import global_to_lidar, lidar_xy
from coirl.sim.batch import ViewSpec, history_and_command
from coirl.sim.loop import Inputs, expert_plan, expert_rear_state, route_target, run_scene
from coirl.sim.metrics import scene_metrics
from coirl.sim.planners import Planner, expert_planner
from coirl.sim.scenes import load_scene, open_world
from coirl.sim.tracker import Limits, track

torch.set_num_threads(1)
D_LIDAR = 0.943713  # LIDAR_TRANSLATION[0]: lidar ahead of the rear axle


@pytest.fixture(scope="module")
def sim_world(tiny_world):
    """The tiny world opened for simulation, every scene re-created once (about 1.3 s each)."""
    w = open_world(tiny_world)
    return w, {n: load_scene(w, n) for n in w.scene_names}


@pytest.fixture(scope="module")
def tiny_ckpt(tiny_world, tmp_path_factory):
    """A checkpoint of an untrained tiny module as ``coirl fit`` writes one (weights, both hparams)."""
    import lightning

    from tests.test_module import tiny_module

    m = tiny_module(strategy="pure_il", il_mask="none", num_past_frames=1, motion="ground")
    data = {"dataroot": str(tiny_world), "version": "v1.0-synth", "image_size": [64, 36], "crop_top": 0,
            "num_past_frames": 1, "normalize_mean": [0.485, 0.456, 0.406], "normalize_std": [0.229, 0.224, 0.225]}
    d = tmp_path_factory.mktemp("sim_ckpt")
    path = d / "tiny.ckpt"
    torch.save({"state_dict": m.state_dict(), "hyper_parameters": dict(m.hparams),
                "datamodule_hyper_parameters": data, "pytorch-lightning_version": lightning.__version__}, path)
    return path, data


# ----------------------------------------------------------------------------- expert



def logged_items(dm, split: str, scene: str, seen: list) -> list:
    """``(tick, sim batch, Dataset item)`` for each ``(tick, batch)`` the probe saw: the item of the
    keyframe ``tick // 5`` of ``scene`` in ``split``."""
    ds = dm.dataset(split)
    a, meta = dm.cache.arrays, dm.cache.meta
    rows = np.flatnonzero(a["scene_idx"] == meta["scenes"].index(scene))
    pos = {int(r): k for k, r in enumerate(ds.indices)}
    return [(t, b, ds[pos[int(rows[t // 5])]]) for t, b in seen]

def test_expert_replay_is_perfect_and_tracked_expert_stays_within_0_3_m(sim_world):
    """The simulator's own check: the expert's log scores no collision, full compliance, no TTC
    violation and progress exactly 1 on all 8 scenes; through the tracker it stays within 0.3 m
    of its log with neither collision nor leaving the road."""
    w, scenes = sim_world
    assert len(scenes) == 8
    for name, sc in scenes.items():
        m = scene_metrics(run_scene(sc, expert_planner()))
        assert (m["collisions"], m["nc"], m["dac"], m["drivable_fraction"], m["ttc"]) == (0, 1.0, 1.0, 1.0, 1.0), name
        assert m["ep"] == pytest.approx(1.0, abs=1e-9) and m["progress_m"] == pytest.approx(m["expert_progress_m"], abs=1e-6)
        assert m["expert_progress_m"] > 10.0
        tracked = run_scene(sc, expert_planner(tracked=True))
        mt = scene_metrics(tracked)
        dev = max(math.dist(tracked.ego[t, :2], expert_rear_state(sc, t)[:2]) for t in range(tracked.t0, tracked.t_end + 1))
        assert dev < 0.3, (name, dev)
        assert (mt["collisions"], mt["dac"]) == (0, 1.0) and mt["ep"] > 0.99, name


def test_command_and_history_at_the_logged_poses_are_the_caches(sim_world, tiny_world):
    """The route-ahead command and the ego history at every logged keyframe of every scene (80,
    all three commands) equal what prepare wrote to the cache."""
    from coirl.datamodules import NuScenesDataModule

    w, scenes = sim_world
    dm = NuScenesDataModule(dataroot=str(tiny_world), image_size=(64, 36), image_cache=False)
    dm.indices("val")
    a, meta = dm.cache.arrays, dm.cache.meta
    cmds = []
    for name, sc in scenes.items():
        rows = np.flatnonzero(a["scene_idx"] == meta["scenes"].index(name))
        for kf in range(sc.keyframes):
            pose = expert_rear_state(sc, kf * 5)
            past = [global_to_lidar(lidar_xy(*expert_rear_state(sc, j * 5)[:3])[None], tuple(pose[:3]))[0]
                    for j in range(max(kf - 2, 0), kf)]
            his, cmd = history_and_command(past, route_target(sc, pose, kf * 5))
            assert cmd == a["cmd"][rows[kf]], (name, kf)
            np.testing.assert_allclose(his.numpy(), a["ego_his_trajs"][rows[kf]], atol=1e-4)
            cmds.append(cmd)
    assert sorted(set(cmds)) == [0, 1, 2]


def test_the_planners_label_is_the_plan_the_tracked_expert_drives(sim_world, tiny_world):
    """The convention check behind every closed-loop row: at every logged keyframe the cache's
    imitation label ``ego_fut_trajs`` (what each planner learns to output: per-step lidar
    displacements) equals, where ``ego_fut_masks`` is set, ``expert_plan`` at that pose (what the
    tracked expert hands the tracker). A planner that outputs its label exactly therefore drives as
    the tracked expert: frames, step timing and units agree between training and the simulator."""
    from coirl.datamodules import NuScenesDataModule

    _, scenes = sim_world
    dm = NuScenesDataModule(dataroot=str(tiny_world), image_size=(64, 36), image_cache=False)
    dm.indices("val")
    a, meta = dm.cache.arrays, dm.cache.meta
    checked = 0
    for name, sc in scenes.items():
        rows = np.flatnonzero(a["scene_idx"] == meta["scenes"].index(name))
        for kf in range(sc.keyframes):
            plan = expert_plan(sc, expert_rear_state(sc, kf * 5), kf * 5)
            mask = a["ego_fut_masks"][rows[kf]].astype(bool)
            np.testing.assert_allclose(plan[mask], a["ego_fut_trajs"][rows[kf]][mask], atol=2e-3, err_msg=f"{name} {kf}")
            checked += int(mask.sum())
    assert checked > 300  # most of the 80 keyframes' 6 steps are inside their scenes


# ----------------------------------------------------------------------------- batch


def test_simulator_batch_at_the_logged_pose_is_the_datamodules(sim_world, tiny_world):
    """A probe planner that replays the log (so the ego sits on the logged poses) sees, at every
    tick, the DataModule's batch of that keyframe: the same pixels (resize to 48 x 28, crop_top 4,
    frame T-1), lidar2img, history and command."""
    from coirl.datamodules import NuScenesDataModule

    w, scenes = sim_world
    name = "scene-0004"  # val, with a pedestrian stepping out
    seen = []

    def probe(ctx):
        seen.append((ctx["t"], ctx["batch"]))
        return ctx["expert_plan"]

    spec = ViewSpec((48, 28), crop_top=4, num_past_frames=1)
    run_scene(scenes[name], Planner("probe", probe, needs_images=True, replay=True), inputs=Inputs(spec, w.calib))
    dm = NuScenesDataModule(dataroot=str(tiny_world), image_size=(48, 28), crop_top=4, num_past_frames=1,
                            image_cache=False)
    assert [t // 5 for t, _ in seen] == list(range(2, 9))
    for t, b, item in logged_items(dm, "val", name, seen):
        for key in ("img", "img_past", "ego_his_trajs", "ego_fut_cmd"):
            assert b[key].shape[1:] == item[key].shape and b[key].dtype == item[key].dtype, key
            assert torch.equal(b[key][0], item[key]), (key, t)
        torch.testing.assert_close(b["lidar2img"][0], item["lidar2img"], rtol=1e-6, atol=1e-6)
        assert b["img"].abs().sum() > 0


# ----------------------------------------------------------------------------- tracker


def _run_plan(state, lidar_plan, steps=30):
    out, acc = track(np.asarray(state, float), lidar_plan, steps)
    lid = np.array([lidar_xy(*o[:3]) for o in out])
    return out, acc, lid


def test_tracker_follows_straight_and_curved_plans():
    """Tracked for the plan's whole 3 s (no re-planning): a straight plan at the ego's speed
    within 1 mm, an accelerating one (1 m/s^2) within 0.1 m, arcs of radius 10 / 20 / -15 m at
    5 / 8 / 6 m/s within 0.15 m at every 0.5 s point and 0.01 rad of the final heading."""
    t = np.arange(7) * 0.5
    l0 = lidar_xy(0.0, 0.0, 0.0)
    straight = l0 + np.stack([10.0 * t, 0 * t], 1)
    _, acc, lid = _run_plan([0, 0, 0, 10.0, 0], straight)
    assert np.abs(lid[4::5] - straight[1:]).max() < 1e-3 and np.abs(acc).max() < 1e-6
    accel = l0 + np.stack([5.0 * t + 0.5 * t * t, 0 * t], 1)
    _, acc, lid = _run_plan([0, 0, 0, 5.0, 0], accel)
    assert np.abs(lid[4::5] - accel[1:]).max() < 0.1 and acc[:10].mean() == pytest.approx(1.0, abs=0.1)
    for R, V in ((10.0, 5.0), (20.0, 8.0), (-15.0, 6.0)):
        Rr = math.copysign(math.sqrt(R * R - D_LIDAR ** 2), R)  # rear-axle radius: the lidar runs on |R|
        th = V / abs(R) * t * np.sign(R)
        rear = np.stack([Rr * np.sin(th), Rr * (1 - np.cos(th))], 1)
        plan = rear + D_LIDAR * np.stack([np.cos(th), np.sin(th)], 1)
        out, _, lid = _run_plan([0, 0, 0, V, 0], plan)
        assert np.hypot(*(lid[4::5] - plan[1:]).T).max() < 0.15, R
        assert abs(math.remainder(out[-1, 2] - th[-1], 2 * math.pi)) < 0.01, R


def test_tracker_respects_its_limits():
    """Plans that ask for too much get the limits: 3 m/s^2 up, 7 m/s^2 down, 0.6 rad of wheel at
    0.8 rad/s, and no reversing for a plan that goes backwards."""
    lim = Limits()
    t = np.arange(7) * 0.5
    l0 = lidar_xy(0.0, 0.0, 0.0)
    _, acc, _ = _run_plan([0, 0, 0, 5.0, 0], l0 + np.stack([5.0 * t + 5.0 * t * t, 0 * t], 1), 10)  # 10 m/s^2
    assert acc.max() == pytest.approx(lim.max_accel)
    out, acc, _ = _run_plan([0, 0, 0, 15.0, 0], np.repeat(l0[None], 7, 0), 25)  # stop now
    assert acc.min() == pytest.approx(-lim.max_decel) and out[-1, 3] == 0.0 and (out[:, 3] >= 0).all()
    th = 4.0 / 3.0 * t  # a 3 m radius (the wheel would need 0.71 rad) at 4 m/s
    out, _, _ = _run_plan([0, 0, 0, 4.0, 0], l0 + np.stack([3 * np.sin(th), 3 * (1 - np.cos(th))], 1), 20)
    steer = np.concatenate([[0.0], out[:, 4]])
    assert np.abs(steer).max() == pytest.approx(lim.max_steer)
    assert np.abs(np.diff(steer)).max() <= lim.max_steer_rate * 0.1 + 1e-12
    out, _, _ = _run_plan([0, 0, 0, 4.0, 0], l0 - np.stack([2.0 * t, 0 * t], 1), 20)  # backwards
    assert (out[:, 3] >= 0).all() and out[-1, 3] == 0.0 and np.diff(out[:, 0]).min() >= 0


# ----------------------------------------------------------------------------- agents


def test_agent_tracks_stack_the_worlds_states_and_limits_are_the_worlds():
    """AgentTracks is the world's States, [A, N]: log_tracks stacks the agents' Trajs (copies); the
    tracker brakes at most as the world's drivers do, at the world's step."""
    from dataclasses import fields

    from coirl.datamodules.synth.traffic import B_MAX, DT, States, Traj
    from coirl.sim import tracker
    from coirl.sim.agents import log_tracks

    def traj(x0, size):
        n = np.arange(3.0)
        return Traj(x0 + n, 2 * n, 0 * n, 1 + 0 * n, n, np.array([True, True, False]), size, 60)

    a, b = traj(0.0, (4.6, 1.9, 1.65)), traj(10.0, (0.7, 0.65, 1.75))
    tr = log_tracks([a, b], ["vehicle.car", "human.pedestrian.adult"], 3)
    assert isinstance(tr, States) and [f.name for f in fields(States)] == ["x", "y", "yaw", "v", "s", "present"]
    np.testing.assert_array_equal(tr.x, [[0, 1, 2], [10, 11, 12]])
    assert tr.present.dtype == bool and tr.present.tolist() == [[True, True, False]] * 2
    np.testing.assert_array_equal(tr.size, [[4.6, 1.9, 1.65], [0.7, 0.65, 1.75]])
    assert tr.n_agents == 2 and tr.category == ["vehicle.car", "human.pedestrian.adult"]
    tr.x[0, 0] = 99.0
    assert a.x[0] == 0.0  # a copy: the reactive mode writes into it
    empty = log_tracks([], [], 4)
    assert empty.x.shape == (0, 4) and empty.n_agents == 0
    assert (Limits().max_decel, tracker.DT) == (B_MAX, DT) == (7.0, 0.1)



def test_reactive_agents_stop_for_a_stopped_ego(sim_world):
    """An ego that stops at once is rear-ended by a logged follower (not its fault); reactive
    followers stop behind it (the world's car-following model)."""
    w, scenes = sim_world
    stop = Planner("stop", lambda ctx: np.zeros((6, 2)))
    logged = scene_metrics(run_scene(scenes["scene-0005"], stop, "log"))
    assert logged["collisions"] == 1 and logged["at_fault_collisions"] == 0
    assert logged["collision_events"][0]["from_behind"]
    reactive = scene_metrics(run_scene(scenes["scene-0005"], stop, "reactive"))
    assert reactive["collisions"] == 0


# ----------------------------------------------------------------------------- metrics


def test_score_formula_and_comfort_derivatives():
    """PDMS multiplies NC and DAC and averages EP, TTC, C 5:5:2; the comfort derivatives are
    exact on a cubic (Savitzky-Golay of order 3, also at the ends)."""
    from coirl.sim.metrics import pdm_score, savgol_derivative

    ok = {"nc": 1.0, "dac": 1.0, "ep": 1.0, "ttc": 1.0, "comfort": 1.0}
    assert pdm_score(ok) == 1.0
    assert pdm_score({**ok, "ep": 0.0}) == pytest.approx(7 / 12)  # standing still, hitting nothing
    assert pdm_score({**ok, "comfort": 0.0}) == pytest.approx(10 / 12)
    assert pdm_score({**ok, "nc": 0.5, "ttc": 0.0}) == pytest.approx(0.5 * 7 / 12)
    assert pdm_score({**ok, "dac": 0.0}) == 0.0
    t = np.arange(30) * 0.1
    x = 2.0 + 3.0 * t - 0.5 * t ** 2 + 0.2 * t ** 3
    np.testing.assert_allclose(savgol_derivative(x, 1), 3.0 - t + 0.6 * t ** 2, atol=1e-9)
    np.testing.assert_allclose(savgol_derivative(x, 2), -1.0 + 1.2 * t, atol=1e-9)


# ----------------------------------------------------------------------------- command line


def _sim(world, *extra):
    return run(["sim", "--data.dataroot", str(world), "--num_threads", "1", *extra])


def test_sim_cv_writes_table_json_and_gifs(tiny_world, tmp_path, capsys):
    out = tmp_path / "cv"
    _sim(tiny_world, "--planner", "cv", "--scenes", "scene-0002,scene-0007", "--out", str(out))
    text = capsys.readouterr().out
    assert "planner constant velocity" in text and "PDMS" in text and "per tick: render" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenes"] == ["scene-0002", "scene-0007"] and summary["ticks"] == 14
    rec = json.loads((out / "scene-0002.json").read_text())
    assert len(rec["ticks"]) == 7 and rec["metrics"]["collisions"] == 1  # cv drives into the slowing car
    assert summary["summary"]["pdms"] == pytest.approx(np.mean([summary["per_scene"][s]["pdms"] for s in summary["scenes"]]))
    from PIL import Image

    with Image.open(out / "scene-0007.gif") as gif:
        assert gif.n_frames == 7 and gif.size[1] == 240
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(out))
    ea.Reload()
    name = summary["planner"]
    assert ea.Scalars(f"sim/{name}/pdms")[0].value == pytest.approx(summary["summary"]["pdms"], abs=1e-6)
    assert [e.value for e in ea.Scalars(f"sim/{name}/scene_pdms")] == pytest.approx(
        [summary["per_scene"][s]["pdms"] for s in summary["scenes"]], abs=1e-6)


@pytest.fixture(scope="module")
def two_actor_ckpts(tiny_world, tmp_path_factory):
    """One untrained CoIRL module (strategy decoupled: an IL and an RL actor, each its own random
    weights; one past frame and the ground motion, as tiny_ckpt) saved twice as ``coirl fit``
    writes it, once with ``model.deploy_actor: il`` and once with ``rl``; and the module itself."""
    import lightning

    from tests.test_module import tiny_module

    m = tiny_module(il_mask="none", num_past_frames=1, motion="ground").eval()
    assert sorted(m.actors) == ["il", "rl"]
    data = {"dataroot": str(tiny_world), "version": "v1.0-synth", "image_size": [64, 36], "crop_top": 0,
            "num_past_frames": 1, "normalize_mean": [0.485, 0.456, 0.406], "normalize_std": [0.229, 0.224, 0.225]}
    d = tmp_path_factory.mktemp("sim_two_actors")
    paths = {}
    for actor in ("il", "rl"):
        paths[actor] = d / f"deploy_{actor}.ckpt"
        torch.save({"state_dict": m.state_dict(), "hyper_parameters": {**dict(m.hparams), "deploy_actor": actor},
                    "datamodule_hyper_parameters": data, "pytorch-lightning_version": lightning.__version__},
                   paths[actor])
    return paths, m


@pytest.mark.parametrize("deploy", ["il", "rl"])
def test_sim_model_runs_the_configured_actor_of_a_two_actor_checkpoint(tiny_world, two_actor_ckpts, tmp_path, capsys,
                                                                       monkeypatch, deploy):
    """Every plan the closed loop drives is the configured actor's own plan on the tick's batch,
    computed here with the saved module, and not the other actor's; the scene record holds it."""
    import coirl.sim.cli as sim_cli

    paths, module = two_actor_ckpts
    other = "rl" if deploy == "il" else "il"
    seen: list[tuple[dict, np.ndarray]] = []
    model_planner = sim_cli.model_planner

    def recording(m):
        p = model_planner(m)

        def fn(ctx):
            out = p.fn(ctx)
            seen.append((ctx["batch"], out))
            return out

        return Planner(p.name, fn, p.needs_images, p.replay)

    monkeypatch.setattr(sim_cli, "model_planner", recording)
    out = tmp_path / deploy
    _sim(tiny_world, "--ckpt_path", str(paths[deploy]), "--scenes", "scene-0004", "--out", str(out), "--no-gif")
    assert f"planner model ({deploy} actor" in capsys.readouterr().out
    rec = json.loads((out / "scene-0004.json").read_text())
    assert len(seen) == len(rec["ticks"]) == 7
    for batch, plan in seen:
        with torch.no_grad():
            direct = module.planner.perceive_all(batch["img"], batch["lidar2img"], batch["ego_fut_cmd"],
                                                 batch.get("img_past"), batch.get("ego_his_trajs"))
        np.testing.assert_allclose(plan, direct[deploy]["mu"][0].double().numpy(), rtol=0, atol=1e-5)
        assert np.abs(plan - direct[other]["mu"][0].double().numpy()).max() > 0.05  # the actors plan differently
    # the recorded global plans are the driven plans (a rigid motion keeps each step's length)
    pts = np.array([t["plan_global_lidar"] for t in rec["ticks"]])
    assert pts.shape == (7, 7, 2)
    np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=1), axis=-1),
                               np.array([np.linalg.norm(p, axis=-1) for _, p in seen]), rtol=0, atol=1e-4)
    assert 0.0 <= rec["metrics"]["pdms"] <= 1.0 and rec["timing_s"]["planner"] > 0


def _error(capsys, *args) -> str:
    with pytest.raises(SystemExit) as e:
        run(["sim", *args])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("coirl: error: "), err
    return err[0]


def test_sim_bad_input_is_one_clear_error(tiny_world, tiny_ckpt, tmp_path, capsys):
    ckpt, data = tiny_ckpt
    real = tmp_path / "real"  # nuScenes tables, no synth_meta.json
    (real / "v1.0-synth").mkdir(parents=True)
    shutil.copy(tiny_world / "v1.0-synth" / "sample.json", real / "v1.0-synth" / "sample.json")
    base: list[str] = []
    msg = _error(capsys, "--planner", "cv")
    assert "--data.dataroot" in msg  # no checkpoint names a world
    msg = _error(capsys, *base, "--data.dataroot", str(real), "--planner", "cv")
    assert "not a synthetic world" in msg and "real nuScenes" in msg
    msg = _error(capsys, *base, "--data.dataroot", str(tiny_world), "--planner", "cv", "--scenes", "scene-0999")
    assert "scene-0999" in msg and "scene-0001" in msg
    msg = _error(capsys, *base, "--data.dataroot", str(tiny_world))
    assert "--ckpt_path" in msg
    state = torch.load(ckpt, weights_only=False)  # a model of 1 past frame, data of none
    state["datamodule_hyper_parameters"] = {**data, "num_past_frames": 0}
    torch.save(state, tmp_path / "mismatch.ckpt")
    msg = _error(capsys, *base, "--data.dataroot", str(tiny_world), "--ckpt_path", str(tmp_path / "mismatch.ckpt"))
    assert "num_past_frames" in msg
    # a checkpoint trained on a world whose cameras are 128 x 72
    other = tmp_path / "other" / "v1.0-synth"
    other.mkdir(parents=True)
    for f in ("sensor.json", "calibrated_sensor.json"):
        shutil.copy(tiny_world / "v1.0-synth" / f, other / f)
    cs = json.loads((other / "calibrated_sensor.json").read_text())
    for c in cs:
        if c["camera_intrinsic"]:
            c["camera_intrinsic"] = [[v * 2 if i < 2 and j < 3 else v for j, v in enumerate(r)]
                                     for i, r in enumerate(c["camera_intrinsic"])]
    (other / "calibrated_sensor.json").write_text(json.dumps(cs))
    sd = [{"calibrated_sensor_token": c["token"], "fileformat": "jpg", "width": 128, "height": 72} for c in cs]
    (other / "sample_data.json").write_text(json.dumps(sd))
    state = torch.load(ckpt, weights_only=False)
    state["datamodule_hyper_parameters"] = {**data, "dataroot": str(other.parent)}
    torch.save(state, tmp_path / "other.ckpt")
    msg = _error(capsys, *base, "--data.dataroot", str(tiny_world), "--ckpt_path", str(tmp_path / "other.ckpt"))
    assert "cameras differ" in msg and "64x36 here, 128x72 there" in msg


# ----------------------------------------------------------------------------- command rules (issue 30)


def test_every_command_rule_is_the_caches_at_logged_poses_and_the_route_frame_ignores_drift(sim_world, tiny_world):
    """At every logged keyframe (80) the route-frame, ego-frame and log commands are the cache's
    ``cmd`` and the route-frame point is the ego-frame one; off the logged pose by 1 m and 4 deg
    (either side) the route-frame point moves by less than 1 cm and its command never changes,
    while the ego-frame rule flips the command at 10 or more of the 80 keyframes."""
    from coirl.datamodules import NuScenesDataModule
    from coirl.sim.command import commands, offset_pose, route_frame_target

    w, scenes = sim_world
    dm = NuScenesDataModule(dataroot=str(tiny_world), image_size=(64, 36), image_cache=False)
    dm.indices("val")
    a, meta = dm.cache.arrays, dm.cache.meta
    flips = {(1.0, 4.0): [0, 0], (-1.0, -4.0): [0, 0]}
    for name, sc in scenes.items():
        rows = np.flatnonzero(a["scene_idx"] == meta["scenes"].index(name))
        for kf in range(sc.keyframes):
            t = kf * 5
            log = expert_rear_state(sc, t)
            assert commands(sc, log, log, t) == dict.fromkeys(("route_frame", "ego_frame", "log"), a["cmd"][rows[kf]])
            np.testing.assert_allclose(route_frame_target(sc, log, t), route_target(sc, log, t), rtol=0, atol=1e-9)
            for (lat, deg), f in flips.items():
                pose = offset_pose(log, lat, math.radians(deg))
                c = commands(sc, pose, log, t)
                assert c["log"] == a["cmd"][rows[kf]]
                assert np.abs(route_frame_target(sc, pose, t) - route_frame_target(sc, log, t)).max() < 0.01
                f[0] += c["route_frame"] != c["log"]
                f[1] += c["ego_frame"] != c["log"]
    assert all(f[0] == 0 and f[1] >= 10 for f in flips.values()), flips


def test_expert_time_at_a_stop_in_the_log_is_the_step_itself():
    """While the logged expert stands (steps 2-5 at s = 2 m), the time the log is at s = 2 is the
    step asked for (so a logged pose keeps its own lookahead); before the stop the first instant,
    after it the last; moving, the unique (interpolated) instant; outside the log its ends."""
    from coirl.sim.command import S_TOL, expert_time_at

    s_log = np.array([0.0, 1.0, 2.0, 2.0, 2.0, 2.0, 3.0, 4.0])
    assert [expert_time_at(s_log, 2.0, t) for t in (2, 3, 5)] == [2.0, 3.0, 5.0]
    assert expert_time_at(s_log, 2.0, 0) == pytest.approx(2.0 - S_TOL, abs=1e-12)
    assert expert_time_at(s_log, 2.0, 7) == pytest.approx(5.0 + S_TOL, abs=1e-12)
    assert expert_time_at(s_log, 3.5, 0) == pytest.approx(6.5, abs=1e-5)
    assert expert_time_at(s_log, 3.5, 7) == pytest.approx(6.5, abs=1e-5)
    assert (expert_time_at(s_log, -1.0, 4), expert_time_at(s_log, 9.0, 1)) == (0.0, 7.0)


# ----------------------------------------------------------------------------- off-log and past frames (issue 30)


def _moved_origin(lat: float, dyaw: float) -> np.ndarray:
    """The lidar origin ``[2]`` of a pose moved ``lat`` m to its left and turned ``dyaw`` rad
    counter-clockwise about its rear axle (``D_LIDAR`` behind the lidar), in the old lidar frame."""
    return np.array([-lat, -D_LIDAR]) + D_LIDAR * np.array([-math.sin(dyaw), math.cos(dyaw)])


def _offset_frame(q: np.ndarray, lat: float, dyaw: float) -> np.ndarray:
    """Lidar-frame points ``q [K, 2]`` of a pose, in the lidar frame of that pose moved as
    :func:`_moved_origin` (by hand)."""
    f = np.array([-math.sin(dyaw), math.cos(dyaw)])  # the new forward, in the old lidar frame
    r = np.array([math.cos(dyaw), math.sin(dyaw)])  # the new right
    d = np.asarray(q, float) - _moved_origin(lat, dyaw)
    return np.stack([d @ r, d @ f], axis=1)


def test_off_log_start_builds_the_batch_at_that_pose(sim_world):
    """Started 1 m left of and 4 deg off the logged pose at keyframe 7: the ego history and the
    expert's future the planner gets are the logged ones moved into that frame (by hand), the
    route-frame command is the log's, the cameras see another image while the past frame (logged
    pose) and lidar2img stay; at keyframe 8, back on the log (the probe replays), the history's
    keyframe 7 point is the moved lidar origin."""
    from coirl.datamodules.synth.rig import LIDAR_TRANSLATION

    assert LIDAR_TRANSLATION[:2] == (D_LIDAR, 0.0)
    w, scenes = sim_world
    sc = scenes["scene-0004"]
    lat, dyaw = 1.0, math.radians(4.0)
    spec = ViewSpec((48, 28), crop_top=4, num_past_frames=1)

    def drive(offset):
        seen = []

        def probe(ctx):
            seen.append((ctx["t"], ctx["batch"], ctx["expert_plan"]))
            return ctx["expert_plan"]

        run = run_scene(sc, Planner("probe", probe, needs_images=True, replay=True), inputs=Inputs(spec, w.calib),
                        first_keyframe=7, start_offset=offset)
        return run, seen

    run0, on = drive((0.0, 0.0))
    run1, off = drive((lat, dyaw))
    assert [t for t, *_ in off] == [35, 40] and run1.start_offset == (lat, dyaw)
    (_, b0, fut0), (_, b1, fut1) = on[0], off[0]
    his0 = b0["ego_his_trajs"][0].double().numpy()
    past = np.stack([-his0[1] - his0[0], -his0[1]])  # logged lidar positions at keyframes 5, 6
    moved = _offset_frame(past, lat, dyaw)
    np.testing.assert_allclose(b1["ego_his_trajs"][0].double().numpy(), np.diff(np.vstack([moved, [0, 0]]), axis=0),
                               rtol=0, atol=2e-5)
    moved_fut = _offset_frame(np.cumsum(fut0, axis=0), lat, dyaw)
    np.testing.assert_allclose(fut1, np.diff(np.vstack([[0, 0], moved_fut]), axis=0), rtol=0, atol=1e-9)
    assert np.abs(fut1 - fut0).max() > 0.2  # the offset is large enough to show
    assert torch.equal(b1["ego_fut_cmd"], b0["ego_fut_cmd"]) and run1.commands[0]["route_frame"] == run1.commands[0]["log"]
    assert (b1["img"] - b0["img"]).abs().mean() > 0.05  # rendered at the moved pose
    assert torch.equal(b1["img_past"], b0["img_past"]) and torch.equal(b1["lidar2img"], b0["lidar2img"])
    (_, c0, _), (_, c1, _) = on[1], off[1]
    assert torch.equal(c1["img"], c0["img"]) and not torch.equal(c1["img_past"], c0["img_past"])
    h0, h1 = c0["ego_his_trajs"][0].double().numpy(), c1["ego_his_trajs"][0].double().numpy()
    np.testing.assert_allclose(h1.sum(0), h0.sum(0), rtol=0, atol=1e-5)  # keyframe 6 stays logged
    # keyframe 7's point moved by the lidar origin's shift (a length: keyframe 8's frame is turned)
    assert np.linalg.norm(h1[1] - h0[1]) == pytest.approx(np.linalg.norm(_moved_origin(lat, dyaw)), abs=1e-5)


def test_two_past_frame_batch_at_the_logged_pose_is_the_datamodules(sim_world, tiny_world):
    """With ``data.num_past_frames: 2`` the simulator's batch at every logged keyframe from the
    scene's start (keyframes 0 and 1 repeat the earliest frame, as the DataModule) is the
    DataModule's: ``img_past [2, 6, 3, H, W]`` newest first, the image, history and command."""
    from coirl.datamodules import NuScenesDataModule

    w, scenes = sim_world
    name = "scene-0002"
    seen = []

    def probe(ctx):
        seen.append((ctx["t"], ctx["batch"]))
        return ctx["expert_plan"]

    spec = ViewSpec((64, 36), num_past_frames=2)
    run_scene(scenes[name], Planner("probe", probe, needs_images=True, replay=True), inputs=Inputs(spec, w.calib),
              first_keyframe=0)
    dm = NuScenesDataModule(dataroot=str(tiny_world), image_size=(64, 36), num_past_frames=2, image_cache=False)
    assert [t // 5 for t, _ in seen] == list(range(0, 9))
    for t, b, item in logged_items(dm, scenes[name].split, name, seen):
        assert b["img_past"].shape[1:3] == (2, 6)
        for key in ("img", "img_past", "ego_his_trajs", "ego_fut_cmd"):
            assert b[key].shape[1:] == item[key].shape and b[key].dtype == item[key].dtype, key
            assert torch.equal(b[key][0], item[key]), (key, t)
        torch.testing.assert_close(b["lidar2img"][0], item["lidar2img"], rtol=1e-6, atol=1e-6)
    assert torch.equal(seen[0][1]["img_past"][0, 0], seen[0][1]["img_past"][0, 1])  # the scene start repeats
    assert not torch.equal(seen[3][1]["img_past"][0, 0], seen[3][1]["img_past"][0, 1])


def test_sim_summary_has_the_flip_counts_benchmark_and_taxonomy(tiny_world, tmp_path, capsys):
    """``coirl sim --scenes all --command ego_frame``: the planner gets the ego-frame rule's
    command; the summary's flip counts are those of the scene records' per-tick commands (the
    constant-velocity planner leaves the route: the ego-frame rule flips, the route frame does
    not), its benchmark means are the summary's and its shares the scenes' failures."""
    out = tmp_path / "cv_all"
    _sim(tiny_world, "--planner", "cv", "--scenes", "all", "--command", "ego_frame", "--out", str(out), "--no-gif",
         "--n_boot", "200")
    text = capsys.readouterr().out
    assert "benchmark: 1 seed(s) x 8 scene(s)" in text and "collision_leader" in text and "route_frame flips" in text
    doc = json.loads((out / "summary.json").read_text())
    assert len(doc["scenes"]) == 8 and doc["command"] == "ego_frame"
    ticks = [tk for s in doc["scenes"] for tk in json.loads((out / f"{s}.json").read_text())["ticks"]]
    assert all(tk["cmd"] == tk["commands"]["ego_frame"] for tk in ticks)
    flips = doc["command_flips"]
    assert flips["ticks"] == len(ticks) == 56
    for rule in ("route_frame", "ego_frame"):
        assert flips["flips"][rule] == sum(tk["commands"][rule] != tk["commands"]["log"] for tk in ticks)
    assert flips["flips"]["route_frame"] == 0 and flips["flips"]["ego_frame"] >= 20
    b = doc["benchmark"]
    for k in ("pdms", "nc", "dac", "ep", "ttc", "comfort"):
        assert b["metrics"][k]["mean"] == pytest.approx(doc["summary"][k], abs=1e-6)
        assert b["metrics"][k]["ci_low"] <= b["metrics"][k]["mean"] <= b["metrics"][k]["ci_high"]
    for c, share in b["taxonomy"]["share"].items():
        assert share == pytest.approx(np.mean([c in m["failures"] for m in doc["per_scene"].values()]), abs=1e-6)
    assert sum(b["taxonomy"]["first"].values()) == pytest.approx(1.0)
    assert b["taxonomy"]["share"]["offroad_curve"] > 0  # constant velocity leaves curved roads


def test_sim_events_carry_what_the_taxonomy_reads(sim_world):
    """From real runs: an ego that stops at once and is rear-ended (scene-0005) is stalled (below
    the EP threshold), not a collision class; constant velocity in scene-0002 drives into an oncoming car (heading about
    180 deg off: crossing / oncoming) and in scene-0003 leaves the road in its curve: the off-road
    step is the first outside (the step before inside), the route bends there and the ego is
    beside it."""
    from coirl.sim.benchmark import scene_failures
    from coirl.sim.metrics import drivable_inside
    from coirl.sim.planners import cv_planner

    w, scenes = sim_world
    stop = scene_metrics(run_scene(scenes["scene-0005"], Planner("stop", lambda ctx: np.zeros((6, 2)))))
    # the tiny world's closed loop lasts 3.5 s: braking from 9 m/s covers a third of the expert's progress
    assert stop["collisions"] == 1 and 0.25 < stop["ep"] < 0.5
    assert scene_failures(stop) == ([], "none") and scene_failures(stop, stall_ep=0.5) == (["stalled"], "stalled")
    cv = scene_metrics(run_scene(scenes["scene-0002"], cv_planner()))
    (ev,) = cv["collision_events"]
    assert ev["category"] == "vehicle.car" and abs(ev["rel_heading_deg"]) > 150 and ev["rel_lon_m"] > 0
    assert ev["before_step"] == ev["step"] - 10 and ev["before_lon_m"] > ev["rel_lon_m"]
    assert scene_failures(cv)[0] == ["collision_crossing_or_cut_in"]
    run = run_scene(scenes["scene-0003"], cv_planner())
    m = scene_metrics(run)
    off, inside = m["offroad"], drivable_inside(run)
    assert off is not None and not inside[off["step"] - run.t0] and inside[:off["step"] - run.t0].all()
    assert off["route_abs_kappa"] >= 0.005 and abs(off["route_offset_m"]) > 1.0
    assert scene_failures(m)[0] == ["offroad_curve"]


def test_sim_command_and_start_offset_options(capsys):
    """``--start_offset 1,4`` is 1 m and 4 degrees (in radians); a malformed one, an unknown
    ``--command`` and ``--n_boot 0`` are one clear error each."""
    from coirl.sim.cli import parse_args

    args = parse_args(["--start_offset", "1,-4", "--command", "ego_frame"])
    assert args.start_offset == (1.0, pytest.approx(math.radians(-4.0))) and args.command == "ego_frame"
    assert parse_args([]).command == "route_frame" and parse_args([]).start_offset is None
    assert "LAT_M,YAW_DEG" in _error(capsys, "--start_offset", "1m", "--planner", "cv")
    assert "--command" in _error(capsys, "--command", "oracle", "--planner", "cv")
    assert "--n_boot" in _error(capsys, "--n_boot", "0", "--planner", "cv")
