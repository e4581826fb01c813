"""Open a synthetic world and re-create its scenes in memory.

A world written by ``coirl data synth`` (:func:`coirl.datamodules.synth.synthesize`) records
its preset and seed in ``synth_meta.json``; its scene plans are re-drawn with
:func:`plan_scenes` (keyframes and image size read back from the tables) and each scene is
re-simulated with :func:`simulate_scene` at the attempt that ``generate_scene`` kept (the
meta's ``attempts``), which is deterministic. The result (road map, agents' movers and
logged trajectories, the expert's trajectory and route) is checked against the world's
``ego_pose`` table and its recorded events, so a world written by another generator version
(or other event rates) is refused rather than evaluated on different roads.

Re-simulating costs 1-2 s per scene; the result is kept in memory per process and pickled
under ``<dataroot>/cache/sim-scenes-<key>/`` (the key changes with the world's files).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coirl.datamodules.cache import DataError
from coirl.datamodules.prepare import make_transform
from coirl.datamodules.schema import CAMERAS
from coirl.datamodules.synth.frames import rear_from_centre
from coirl.datamodules.synth.generate import (PRESETS, STEPS_PER_KEYFRAME, WORLD_VERSION, ScenePlan, keyframe_timestamp,
                                              plan_scenes, simulate_scene)
from coirl.datamodules.synth.rig import Calibration, rig_calibration
from coirl.datamodules.synth.traffic import Mover, Traj
from coirl.datamodules.synth.world import Path as RoutePath, World
from coirl.datamodules.synth.writer import LIDAR_CHANNEL

SCENE_CACHE_FORMAT = 1  # bump when SimScene (or what it holds) changes: old pickles are ignored


@dataclass
class SimWorld:
    """A synthetic world on disk: its meta, splits, calibration and scene plans (by name)."""

    dataroot: Path
    version: str
    meta: dict
    splits: dict[str, list[str]]
    calib: Calibration
    image_size: tuple[int, int]
    keyframes: int
    plans: dict[str, ScenePlan]
    attempts: dict[str, int]

    @property
    def scene_names(self) -> list[str]:
        return list(self.plans)


@dataclass
class SimScene:
    """One re-created scene: road map, expert, route and agents (10 Hz, ``N`` steps).

    ``expert``: the expert's box-centre trajectory (:class:`Traj`, ``N`` steps); ``route``: the
    path the expert drives (its lane, with any lane-change detour); ``agents`` / ``movers``: the
    logged agent trajectories and the movers that made them, in the world's priority order.
    """

    name: str
    plan: ScenePlan
    world: World
    expert: Traj
    route: RoutePath
    agents: list[Traj]
    movers: list[Mover]
    events: list[str]
    tags: list[str]
    split: str

    @property
    def n_steps(self) -> int:
        return self.expert.n

    @property
    def keyframes(self) -> int:
        return self.plan.keyframes


def read_calibration(dataroot: str | Path, version: str) -> Calibration:
    """The camera and lidar setup of ``<dataroot>/<version>`` (first keyframe's sample_data sizes)."""
    d = Path(dataroot) / version
    try:
        sensors = {s["token"]: s["channel"] for s in json.loads((d / "sensor.json").read_text())}
        cs = json.loads((d / "calibrated_sensor.json").read_text())
        sd = json.loads((d / "sample_data.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"{d}: cannot read the sensor tables ({err})") from None
    by_ch = {sensors.get(c["sensor_token"]): c for c in cs}
    ch_of = {c["token"]: ch for ch, c in by_ch.items()}
    sizes: dict[str, tuple[int, int]] = {}
    for rec in sd:  # the first image of each camera
        ch = ch_of.get(rec["calibrated_sensor_token"])
        if ch in CAMERAS and ch not in sizes:
            sizes[ch] = (int(rec["width"]), int(rec["height"]))
            if len(sizes) == len(CAMERAS):
                break
    missing = [ch for ch in (*CAMERAS, LIDAR_CHANNEL) if ch not in by_ch] + [ch for ch in CAMERAS if ch not in sizes]
    if missing:
        raise DataError(f"{d}: no calibrated sensor / image for {', '.join(dict.fromkeys(missing))}")
    cam2ego = np.stack([make_transform(by_ch[ch]["translation"], by_ch[ch]["rotation"]) for ch in CAMERAS])
    K = np.stack([np.asarray(by_ch[ch]["camera_intrinsic"], float) for ch in CAMERAS])
    lid = by_ch[LIDAR_CHANNEL]
    return Calibration(cam2ego, K, np.asarray([sizes[ch] for ch in CAMERAS], np.int64),
                       make_transform(lid["translation"], lid["rotation"]))


def open_world(dataroot: str | Path, version: str = "v1.0-synth") -> SimWorld:
    """Read a synthetic world's meta, splits, calibration and scene plans.

    Raises:
        DataError: not a synthetic world (real nuScenes cannot be re-rendered), a world of
            another generator version, tables that do not match the re-drawn plans, or a
            calibration other than the renderer's rig.
    """
    root = Path(dataroot)
    meta_f = root / "synth_meta.json"
    if not meta_f.is_file():
        what = "holds nuScenes tables but " if (root / version / "sample.json").is_file() else ""
        raise DataError(f"dataroot {root} {what}is not a synthetic world (no synth_meta.json): coirl sim re-renders "
                        "the cameras at the closed-loop ego pose, which needs the world's generator; real nuScenes "
                        "logs cannot be re-rendered (point --data.dataroot at a world written by coirl data synth)")
    meta = json.loads(meta_f.read_text())
    have = int(meta.get("world_version", 1))
    if have != WORLD_VERSION:
        raise DataError(f"{root} holds a synthetic world of version {have}; this generator is at version "
                        f"{WORLD_VERSION}, so its scenes cannot be re-created: re-synthesise it")
    preset, seed = meta.get("preset", "demo"), int(meta.get("seed", 0))
    if preset not in PRESETS:
        raise DataError(f"{meta_f}: unknown preset {preset!r}")
    d = root / version
    try:
        scenes_tab = json.loads((d / "scene.json").read_text())
        splits = json.loads((d / "splits.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"{d}: cannot read scene.json / splits.json ({err})") from None
    clips = {c["name"] for c in (meta.get("recovery") or {}).get("clips", [])}  # recovery clips: not re-created
    kfs = {int(s["nbr_samples"]) for s in scenes_tab if s["name"] not in clips}
    if len(kfs) != 1:
        raise DataError(f"{d}: scenes of different lengths {sorted(kfs)}: not one synthetic world")
    calib = read_calibration(root, version)
    image_size = (int(calib.size[0][0]), int(calib.size[0][1]))
    diff = calib.differences(rig_calibration(image_size))
    if diff:
        raise DataError(f"{d}: the camera setup differs from the synthetic rig the renderer uses ({'; '.join(diff)})")
    plans = plan_scenes(preset, seed, len(meta["scenes"]), kfs.pop(), image_size)
    for p, m in zip(plans, meta["scenes"]):
        if (p.name, p.location, p.route) != (m["name"], m["location"], m["route"]):
            raise DataError(f"{meta_f}: scene {m['name']} ({m['location']}, {m['route']}) is not what preset "
                            f"{preset!r} seed {seed} plans ({p.name}, {p.location}, {p.route}); the world was "
                            "written with other settings and cannot be re-created")
    return SimWorld(root, version, meta, splits, calib, image_size, plans[0].keyframes,
                    {p.name: p for p in plans}, {m["name"]: int(m.get("attempts", 1)) - 1 for m in meta["scenes"]})


def select_scenes(world: SimWorld, which: str) -> list[str]:
    """Scene names of ``which``: a split of ``splits.json`` (``val``, ``train``, ...), ``all``,
    or scene names separated by commas or spaces.

    Raises:
        DataError: an unknown scene or split (the known ones listed).
    """
    which = which.strip()
    if which == "all":
        return world.scene_names
    if which in world.splits:  # a train split's recovery clips are not scenes the loop can re-create
        return [n for n in world.splits[which] if n in world.plans]
    names = [n for n in which.replace(",", " ").split() if n]
    unknown = [n for n in names if n not in world.plans]
    if unknown or not names:
        known = ", ".join(world.scene_names[:6]) + (", ..." if len(world.plans) > 6 else "")
        raise DataError(f"--scenes: unknown scene {unknown[0] if unknown else which!r} in {world.dataroot}; its scenes "
                        f"are {known} (or a split: {', '.join(k for k in ('train', 'val') if k in world.splits)}, all)")
    return names


_MEMO: dict[tuple[str, str], SimScene] = {}


def _cache_dir(world: SimWorld) -> Path:
    st = (world.dataroot / "synth_meta.json").stat()
    key = hashlib.sha1(f"{SCENE_CACHE_FORMAT}|{WORLD_VERSION}|{st.st_size}|{st.st_mtime_ns}|{world.version}".encode()).hexdigest()[:12]
    return world.dataroot / "cache" / f"sim-scenes-{key}"


def load_scene(world: SimWorld, name: str) -> SimScene:
    """Re-create scene ``name`` (memoised per process, pickled under the world's cache folder).

    Raises:
        DataError: the re-simulated expert does not reproduce the world's ego poses.
    """
    key = (str(world.dataroot.resolve()), name)
    if key in _MEMO:
        return _MEMO[key]
    f = _cache_dir(world) / f"{name}.pkl"
    scene = None
    if f.is_file():
        try:
            with open(f, "rb") as fh:
                scene = pickle.load(fh)
        except Exception:  # noqa: BLE001 - a stale or broken pickle is rebuilt
            scene = None
    if scene is None:
        scene = _simulate(world, name)
        _write_pickle(f, scene)
    _MEMO[key] = scene
    return scene


def _write_pickle(f: Path, scene: SimScene) -> None:
    try:
        f.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{f.name}.", dir=f.parent)
        with os.fdopen(fd, "wb") as fh:
            pickle.dump(scene, fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, f)
    except OSError:  # a read-only dataroot: keep it in memory only
        pass


def _simulate(world: SimWorld, name: str) -> SimScene:
    plan = world.plans[name]
    sim = simulate_scene(plan, world.attempts[name])
    placed, ego = sim.events, sim.ego
    _check_ego_poses(world, plan, sim.expert)
    rec = next(m for m in world.meta["scenes"] if m["name"] == name)
    if (list(placed), list(ego.tags)) != (list(rec.get("events", placed)), list(rec.get("ego", ego.tags))):
        raise DataError(f"{name}: re-simulated with events {placed} (ego {ego.tags}), but the world records "
                        f"{rec.get('events')} (ego {rec.get('ego')}): it was written with other event rates and "
                        "cannot be re-created")
    split = next((s for s in ("train", "val") if name in world.splits.get(s, [])), "other")
    return SimScene(name, plan, sim.world, sim.expert, ego.path, sim.agents, sim.movers, list(placed), list(ego.tags), split)


_POSES: dict[str, dict[int, tuple]] = {}


def _check_ego_poses(world: SimWorld, plan: ScenePlan, expert: Traj, tol: float = 1e-6) -> None:
    """The re-simulated expert must give the world's ``ego_pose`` rows of every keyframe."""
    key = str(world.dataroot.resolve())
    if key not in _POSES:
        rows = json.loads((world.dataroot / world.version / "ego_pose.json").read_text())
        _POSES[key] = {int(r["timestamp"]): (r["translation"], r["rotation"]) for r in rows}
    poses = _POSES[key]
    for kf in range(plan.keyframes):
        t = kf * STEPS_PER_KEYFRAME
        ts = keyframe_timestamp(plan, kf)
        if ts not in poses:
            raise DataError(f"{world.dataroot}: no ego pose at {ts} for {plan.name} keyframe {kf}")
        (tx, ty, _), (qw, _, _, qz) = poses[ts]
        yaw = float(expert.yaw[t])
        ox, oy = rear_from_centre(float(expert.x[t]), float(expert.y[t]), yaw)
        dyaw = abs(math.remainder(2 * math.atan2(qz, qw) - yaw, 2 * math.pi))
        if abs(ox - tx) > tol or abs(oy - ty) > tol or dyaw > 1e-6:
            raise DataError(f"{plan.name}: the re-simulated expert is {math.hypot(ox - tx, oy - ty):.3g} m from the "
                            f"world's ego pose at keyframe {kf}: the world was written by another generator and "
                            "cannot be re-created")
