"""Recovery clips of the synthetic world (issue 31 item 3, ``datamodules/synth/recovery.py``).

One tiny pair of worlds (4 scenes of 11 keyframes, 3 of them train, images 32 x 18): the ``demo`` preset and
``demo_recovery``, the same seed. The recovery world must hold the demo world's scenes bit for bit,
add its clips to the train split only, start each clip at the drawn offset from the expert's logged
pose, and drive back towards the route, which is what its imitation labels then say.
"""

from __future__ import annotations

import filecmp
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from coirl.datamodules.synth import synthesize
from coirl.datamodules.synth.generate import PRESETS
from coirl.datamodules.synth.recovery import RecoverySpec

SIZE, SCENES, KEYFRAMES = (32, 18), 4, 11


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    root = tmp_path_factory.mktemp("recovery")
    kw = dict(seed=3, scenes=SCENES, image_size=SIZE, keyframes=KEYFRAMES, workers=1, progress=False)
    return synthesize(root / "demo", preset="demo", **kw), synthesize(root / "rec", preset="demo_recovery", **kw)


def _table(root: Path, name: str) -> list[dict]:
    return json.loads((root / "v1.0-synth" / f"{name}.json").read_text())


def test_the_recovery_world_holds_the_demo_world_bit_for_bit_and_adds_train_clips(worlds):
    demo, rec = worlds
    for t in ("sample", "ego_pose", "sample_data", "sample_annotation", "instance", "log"):
        a, b = _table(demo, t), _table(rec, t)
        assert len(b) > len(a) and b[:len(a)] == a, t  # the clips come after every scene's records
    scenes = [s for s in _table(rec, "scene") if "-recovery-" not in s["name"]]
    assert scenes == _table(demo, "scene")
    files = sorted(p.relative_to(demo) for p in (demo / "samples").rglob("*") if p.is_file())
    assert len(files) == SCENES * KEYFRAMES * 7
    assert all(filecmp.cmp(demo / f, rec / f, shallow=False) for f in files)
    meta_d, meta_r = (json.loads((w / "synth_meta.json").read_text()) for w in worlds)
    assert meta_r["scenes"] == meta_d["scenes"] and "recovery" not in meta_d
    clips = meta_r["recovery"]["clips"]
    spec = RecoverySpec.of(PRESETS["demo_recovery"]["recovery"])
    n_train = len(json.loads((demo / "v1.0-synth" / "splits.json").read_text())["train"])
    assert n_train == SCENES - 1
    assert len(clips) + len(meta_r["recovery"]["dropped"]) == n_train * spec.clips_per_scene
    assert len(clips) >= n_train  # most draws pass the checks
    sp_d, sp_r = (json.loads((w / "v1.0-synth" / "splits.json").read_text()) for w in worlds)
    names = [c["name"] for c in clips]
    assert sp_r["train"] == sp_d["train"] + names
    assert {k: v for k, v in sp_r.items() if not k.startswith("train")} == \
        {k: v for k, v in sp_d.items() if not k.startswith("train")}
    lengths = {s["name"]: s["nbr_samples"] for s in _table(rec, "scene")}
    assert all(lengths[n] == 9 for n in names)
    for c in clips:
        assert 0.3 <= abs(c["lateral_m"]) <= 1.2 and abs(c["yaw_rad"]) <= math.radians(6.0)
        assert 2 <= c["first_keyframe"] <= KEYFRAMES - 9


def test_a_clip_starts_at_its_offset_and_drives_back_to_the_route(worlds):
    from coirl.datamodules.synth.recovery import recovery_drive
    from coirl.sim.command import offset_pose
    from coirl.sim.loop import expert_rear_state, run_scene
    from coirl.sim.planners import expert_planner
    from coirl.sim.scenes import load_scene, open_world

    _, rec = worlds
    world = open_world(rec)  # the clips are not re-created scenes: the world still opens
    assert sorted(world.plans) == [f"scene-{i + 1:04d}" for i in range(SCENES)]
    poses = {p["timestamp"]: p for p in _table(rec, "ego_pose")}
    samples = {s["token"]: s for s in _table(rec, "sample")}
    scene_of = {s["name"]: s for s in _table(rec, "scene")}
    clips = json.loads((rec / "synth_meta.json").read_text())["recovery"]["clips"]
    for c in clips:
        scene = load_scene(world, c["of"])
        tok, xy = scene_of[c["name"]]["first_sample_token"], []
        while tok:
            p = poses[samples[tok]["timestamp"]]
            xy.append((p["translation"][0], p["translation"][1], 2 * math.atan2(p["rotation"][3], p["rotation"][0])))
            tok = samples[tok]["next"]
        assert len(xy) == 9
        want = offset_pose(expert_rear_state(scene, 5 * c["first_keyframe"]), c["lateral_m"], c["yaw_rad"])
        assert np.allclose(xy[0][:2], want[:2], atol=1e-9) and abs(math.remainder(xy[0][2] - want[2], 2 * math.pi)) < 1e-9
        # the clip is the drive, and the drive is the closed loop's tracked expert from that start
        k0, t0 = c["first_keyframe"], 5 * c["first_keyframe"]
        drive = recovery_drive(SimpleNamespace(expert=scene.expert, ego=SimpleNamespace(path=scene.route)), k0,
                               c["lateral_m"], c["yaw_rad"], 9)
        loop = run_scene(scene, expert_planner(tracked=True), "log", first_keyframe=k0,
                         start_offset=(c["lateral_m"], c["yaw_rad"])).ego
        assert np.array_equal(drive, loop[t0:t0 + 41])
        assert np.allclose(np.asarray(xy)[:, :2], drive[::5, :2], atol=1e-9)
        # driven, not put back: every 0.1 s step of the rear axle goes along its heading (no sideways slip)
        d = np.diff(drive[:, :2], axis=0)
        yaw = drive[:, 2]
        mid = yaw[:-1] + 0.5 * np.angle(np.exp(1j * np.diff(yaw)))  # the step's mean heading
        assert np.abs(-np.sin(mid) * d[:, 0] + np.cos(mid) * d[:, 1]).max() < 0.01
        off = [_route_distance(scene, x, y, yaw) for x, y, yaw in xy]
        assert off[0] == pytest.approx(abs(c["lateral_m"]), abs=0.15)
        assert max(off[4:]) < 0.5 * abs(c["lateral_m"]) + 0.15, (c, np.round(off, 2))  # back within 2 s


def _route_distance(scene, x: float, y: float, yaw: float) -> float:
    """Distance (m) of the box centre of the rear-axle pose from the route, on a 0.05 m resampling."""
    from coirl.datamodules.synth.frames import centre_from_rear

    cx, cy = centre_from_rear(x, y, yaw)
    s = np.arange(scene.route.s[0], scene.route.s[-1], 0.05)
    px, py, _ = scene.route.pose(s)
    return float(np.min(np.hypot(px - cx, py - cy)))


def test_the_datamodule_trains_on_the_clips_and_validates_on_the_demo_worlds_keyframes(worlds, tmp_path):
    from coirl.datamodules import NuScenesDataModule

    demo, rec = worlds
    dms = [NuScenesDataModule(dataroot=str(w), image_size=SIZE, cache_dir=str(tmp_path / w.name), image_cache=False,
                              prepare_workers=0) for w in worlds]
    tr_d, tr_r = (len(dm.indices("train")) for dm in dms)
    clips = json.loads((rec / "synth_meta.json").read_text())["recovery"]["clips"]
    assert tr_r == tr_d + 9 * len(clips)
    vals = [dm.cache.meta["tokens"][i] for dm in dms for i in dm.indices("val")]
    assert vals[:len(vals) // 2] == vals[len(vals) // 2:] and len(vals) > 0
    a_d, a_r = dms[0].cache.arrays, dms[1].cache.arrays
    for i_d, i_r in zip(dms[0].indices("val"), dms[1].indices("val")):
        assert np.array_equal(a_d["ego_fut_trajs"][i_d], a_r["ego_fut_trajs"][i_r])


@pytest.mark.parametrize("entry, field", [({"clip_per_scene": 2}, "unknown fields"), ({"lateral_m": [1.0, 0.5]}, "lateral_m"),
                                          ({"yaw_deg": [-1.0, 2.0]}, "yaw_deg"), ({"clips_per_scene": 0}, "clips_per_scene"),
                                          ({"keyframes": 20}, "keyframes"), ({"clips_per_scene": 11}, "clips_per_scene")])
def test_a_bad_recovery_entry_names_its_field(entry, field):
    with pytest.raises(ValueError, match=field):
        RecoverySpec.of(entry)
    assert RecoverySpec.of(None) is None and RecoverySpec.of({}) is None
    with pytest.raises(ValueError, match="does not fit a scene of 10 keyframes"):
        RecoverySpec().check(10)


def test_a_clip_that_leaves_the_road_is_redrawn_then_dropped(tmp_path):
    """Starts 15 m off the route lie off the road: every attempt fails the expert's checks, so no clip
    is written and each drop says why."""
    from coirl.datamodules.synth.generate import plan_scenes, recovery_clips, simulate_scene
    from coirl.datamodules.synth.render_setup import scene_renderer

    plan = plan_scenes("demo_recovery", 3, 1, KEYFRAMES, SIZE)[0]
    sim = simulate_scene(plan, 0)
    sr = scene_renderer(sim.world, plan.seed, plan.image_size, [m.category for m in sim.movers])
    spec = RecoverySpec(clips_per_scene=2, lateral_m=(15.0, 15.0), attempts=2)
    out = recovery_clips(plan, sim, sr, tmp_path, spec)
    assert [c.get("dropped") for c in out] == [True, True]
    assert all("leaves the drivable area" in " ".join(c["recovery"]["problems"]) for c in out)
    assert not any(tmp_path.rglob("*.jpg"))
    ok = recovery_clips(plan, sim, sr, tmp_path, RecoverySpec(clips_per_scene=1))
    assert len(ok[0]["frames"]) == 9 and len(list(tmp_path.rglob("*.jpg"))) == 9 * 6
