"""The closed loop of one scene: every 0.5 s render, build the batch, plan, track for 5 x 0.1 s.

Start: keyframe :data:`FIRST_KEYFRAME` (= ``N_HISTORY``, 1 s in), on the expert's logged state
(pose, speed, the route's curvature as the wheel angle), or off it by ``start_offset`` (metres
to the left, radians counter-clockwise: :func:`coirl.sim.command.offset_pose`; a replaying
planner is back on its log from the next step); the keyframes before it are the ego's history
(its past camera frames rendered at the logged poses). So every planner starts with the two
past displacements the dataset gives a keyframe that far into its scene. End: the scene's last
keyframe (the agents' logs end there).

Per tick at step ``t`` (keyframe ``k``):

1. the command by the run's rule (:mod:`.command`: by default the route's own geometry 3 s
   ahead of the ego's progress along it, in the route's frame; or in the ego's frame; or the
   log's), every rule's command kept for the flip counts;
2. the history: the ego's own closed-loop lidar positions at keyframes ``k - 2``, ``k - 1``;
3. for image planners: the six cameras rendered at the ego's pose with the agents of step ``t``,
   the past frames those of the ego's previous ticks (:mod:`.render`, :mod:`.batch`); for
   privileged planners: the agents of step ``t`` (and their next keyframe's boxes) and the
   drivable area, in the lidar frame of the ego's pose (:func:`coirl.sim.batch.agent_keys`);
4. the plan, with its speed or its steering taken from the log under ``decouple``
   (:mod:`.decouple`, a diagnostic; ``none`` by default), then :func:`coirl.sim.tracker.track`
   (or the expert's log for ``expert``);
5. reactive agents re-plan against the ego's constant-velocity prediction (:mod:`.agents`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from coirl.config import UserError
from coirl.datamodules.schema import CAMERAS, N_HISTORY
from coirl.datamodules.synth.frames import centre_from_rear, global_to_lidar, lidar_xy, plan_to_global
from coirl.datamodules.synth.generate import STEPS_PER_KEYFRAME
from coirl.datamodules.synth.render_setup import SceneRenderer
from coirl.datamodules.synth.rig import Calibration
from coirl.datamodules.synth.traffic import DT
from coirl.sim.agents import REACT_HORIZON_S, AgentTracks, ego_prediction, log_tracks, react
from coirl.sim.batch import (ViewSpec, agent_keys, drivable_bev, history_and_command, lidar2img, normalised_views,
                             planner_batch)
from coirl.sim.command import COMMAND_RULES, commands, offset_pose, path_arclength, route_target  # noqa: F401
from coirl.sim.decouple import DECOUPLE_MODES, decouple as decoupled_plan
from coirl.sim.expert import expert_plan, expert_rear_state, log_progress  # noqa: F401
from coirl.sim.planners import Planner
from coirl.sim.render import render_views, scene_renderer
from coirl.sim.scenes import SimScene
from coirl.sim.tracker import Gains, Limits, track

FIRST_KEYFRAME = N_HISTORY
AGENT_MODES = ("log", "reactive")


@dataclass
class SceneRun:
    """What one closed-loop run produced (all steps of the scene, 10 Hz, ``N`` steps).

    ego ``[N, 5]`` rear-axle state ``x, y, yaw, v, steer`` (the logged expert before ``t0``);
    accel ``[N]`` applied in the step ending there; plans: per tick ``(t, cmd, [n + 1, 2]``
    global lidar positions ``)`` of the plan the tracker followed (after ``decouple``); commands:
    per tick every rule's command (:func:`coirl.sim.command.commands`), ``command`` the rule that
    drove; ``decouple``: the mode of :data:`coirl.sim.decouple.DECOUPLE_MODES`; timing: seconds
    summed over the ticks per stage.
    """

    scene: SimScene
    planner: str
    agents_mode: str
    t0: int
    t_end: int
    ego: np.ndarray
    accel: np.ndarray
    tracks: AgentTracks
    plans: list[tuple[int, int, np.ndarray]] = field(default_factory=list)
    timing: dict[str, float] = field(default_factory=dict)
    ticks: int = 0
    front: list[np.ndarray] = field(default_factory=list)
    command: str = "route_frame"
    commands: list[dict[str, int]] = field(default_factory=list)
    start_offset: tuple[float, float] = (0.0, 0.0)
    decouple: str = "none"


@dataclass
class Inputs:
    """What image planners need: the view settings and the world's calibration; privileged
    planners: the world's ``dataroot`` (its map) and ``maps``, the map layers' indexes (filled once)."""

    spec: ViewSpec | None
    calib: Calibration | None
    dataroot: str | None = None
    maps: dict = field(default_factory=dict)


def _replay_expert(scene: SimScene, ego: np.ndarray, accel: np.ndarray, first: int, last: int) -> None:
    """The ego replays the expert's log over steps ``first..last``: rear-axle states ``ego [N, 5]``
    and accelerations ``accel [N]`` (0 at step 0), in place."""
    for j in range(first, last + 1):
        ego[j] = expert_rear_state(scene, j)
        accel[j] = (scene.expert.v[j] - scene.expert.v[j - 1]) / DT if j > 0 else 0.0


def _history_and_commands(scene: SimScene, ego: np.ndarray, k: int, t: int) -> tuple[torch.Tensor, dict[str, int]]:
    """The planner's ego history (its last keyframes' lidar positions in the current lidar frame,
    as :func:`history_and_command` gives it) and every rule's driving command at keyframe ``k``
    (step ``t``)."""
    pose = ego[t]
    past = [global_to_lidar(lidar_xy(*ego[j * STEPS_PER_KEYFRAME, :3])[None], tuple(pose[:3]))[0]
            for j in range(max(k - N_HISTORY, 0), k)]
    his, _ = history_and_command(past, np.zeros(2))
    return his, commands(scene, pose, expert_rear_state(scene, t), t)


def _tick_batch(scene: SimScene, ego: np.ndarray, k: int, t: int, command: str, planner: Planner,
                inputs: Inputs | None, tracks: AgentTracks) -> tuple[dict[str, torch.Tensor], dict[str, int]]:
    """The batch of one at keyframe ``k`` (step ``t``) without images: ego_his_trajs ``[1, 2, 2]``,
    ego_fut_cmd ``[1, 3]`` (rule ``command``), and for a privileged planner the agents of ``tracks``
    and the drivable area at the ego's pose (:func:`agent_keys`, :func:`drivable_bev`); and every
    rule's command."""
    ego_his, cmds = _history_and_commands(scene, ego, k, t)
    batch = {"ego_his_trajs": ego_his[None],
             "ego_fut_cmd": torch.nn.functional.one_hot(torch.tensor(cmds[command]), 3).float()[None]}
    if planner.needs_privileged:
        pose = tuple(float(v) for v in ego[t, :3])
        batch.update(agent_keys(tracks, t, pose))
        batch["drivable_bev"] = drivable_bev(scene.plan.location, pose, inputs.dataroot, inputs.maps)
    return batch, cmds


def _check_run_args(planner: Planner, agents_mode: str, inputs: Inputs | None, command: str, decouple: str) -> None:
    if agents_mode not in AGENT_MODES:
        raise UserError(f"--agents {agents_mode!r} is not one of {', '.join(AGENT_MODES)}")
    if command not in COMMAND_RULES:
        raise UserError(f"--command {command!r} is not one of {', '.join(COMMAND_RULES)}")
    if decouple not in DECOUPLE_MODES:
        raise UserError(f"--decouple {decouple!r} is not one of {', '.join(DECOUPLE_MODES)}")
    if planner.needs_images and (inputs is None or inputs.spec is None or inputs.calib is None):
        raise ValueError(f"planner {planner.name!r} needs the view settings and calibration (inputs)")
    if planner.needs_privileged and (inputs is None or inputs.dataroot is None):
        raise ValueError(f"planner {planner.name!r} needs the world's dataroot for its map (inputs.dataroot)")


def _start(scene: SimScene, t0: int, start_offset: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The ego's states ``[N, 5]`` (NaN after ``t0``) and accelerations ``[N]``: the log replayed up
    to the start tick, the start moved by ``start_offset`` (lateral m, heading rad)."""
    ego, accel = np.full((scene.n_steps, 5), np.nan), np.zeros(scene.n_steps)
    _replay_expert(scene, ego, accel, 0, t0)
    if any(start_offset):
        ego[t0] = offset_pose(ego[t0], float(start_offset[0]), float(start_offset[1]))
    return ego, accel


def run_scene(scene: SimScene, planner: Planner, agents_mode: str = "log", inputs: Inputs | None = None,
              limits: Limits = Limits(), gains: Gains = Gains(), first_keyframe: int = FIRST_KEYFRAME,
              keep_front: bool = False, renderer: SceneRenderer | None = None, command: str = "route_frame",
              start_offset: tuple[float, float] = (0.0, 0.0), decouple: str = "none") -> SceneRun:
    """Drive ``planner`` through ``scene`` in closed loop (module docstring). ``inputs``: needed
    when ``planner.needs_images``; ``keep_front``: keep the front camera of every tick (for the GIF;
    rendered for it alone when the planner needs no images); ``renderer``: a prebuilt
    :func:`scene_renderer` (else built here when needed); ``command``: the rule of the planner's
    command (:data:`coirl.sim.command.COMMAND_RULES`); ``start_offset``: ``(lateral m, heading rad)``
    of the start off the logged pose (left / counter-clockwise positive; the history keyframes stay
    logged); ``decouple``: the plan's speed or steering from the log (:mod:`coirl.sim.decouple`;
    ``none``: the plan as given)."""
    _check_run_args(planner, agents_mode, inputs, command, decouple)
    K, N = scene.keyframes, scene.n_steps
    k0 = min(max(int(first_keyframe), 0), K - 2)
    t0, t_end = k0 * STEPS_PER_KEYFRAME, (K - 1) * STEPS_PER_KEYFRAME
    ego, accel = _start(scene, t0, start_offset)
    cats = [m.category for m in scene.movers]
    tracks = log_tracks(scene.agents, cats, N)
    log = log_tracks(scene.agents, cats, N) if agents_mode == "reactive" else tracks
    timing = {"render": 0.0, "batch": 0.0, "planner": 0.0, "tracker": 0.0, "agents": 0.0}
    run = SceneRun(scene, planner.name, agents_mode, t0, t_end, ego, accel, tracks, timing=timing, command=command,
                   start_offset=(float(start_offset[0]), float(start_offset[1])), decouple=decouple)
    sr = renderer if renderer is not None or not (planner.needs_images or keep_front) else \
        scene_renderer(scene, channels=CAMERAS if planner.needs_images else ("CAM_FRONT",))
    l2i = lidar2img(inputs.calib, inputs.spec) if planner.needs_images else None
    P = inputs.spec.num_past_frames if planner.needs_images else 0
    views: dict[int, torch.Tensor] = {}

    def views_at(k: int) -> torch.Tensor:
        if k not in views:
            tk = k * STEPS_PER_KEYFRAME
            c0 = time.perf_counter()
            imgs = render_views(sr, tracks, tk, tuple(ego[tk, :3]))
            c1 = time.perf_counter()
            views[k] = normalised_views(imgs, inputs.spec)
            timing["render"] += c1 - c0
            timing["batch"] += time.perf_counter() - c1
            if keep_front and k >= k0:
                run.front.append(imgs["CAM_FRONT"])
        return views[k]

    n_pred = int(round(REACT_HORIZON_S / DT)) + 1
    for k in range(k0, K - 1):
        t = k * STEPS_PER_KEYFRAME
        pose = ego[t]
        c0 = time.perf_counter()
        batch, cmds = _tick_batch(scene, ego, k, t, command, planner, inputs, tracks)
        cmd = cmds[command]
        run.commands.append(cmds)
        timing["batch"] += time.perf_counter() - c0
        if planner.needs_images:
            img = views_at(k)
            past_views = [views_at(max(k - p, 0)) for p in range(1, P + 1)]
            batch = {**batch, **planner_batch(img, past_views, l2i, batch["ego_his_trajs"][0], cmd)}
        elif keep_front:
            c1 = time.perf_counter()
            run.front.append(render_views(sr, tracks, t, tuple(pose[:3]), jpeg=False)["CAM_FRONT"])
            timing["render"] += time.perf_counter() - c1
        c1 = time.perf_counter()
        plan = np.asarray(planner.fn({"batch": batch, "expert_plan": expert_plan(scene, pose, t), "scene": scene,
                                      "t": t}), float)
        plan = decoupled_plan(decouple, plan, scene, pose, t)
        c2 = time.perf_counter()
        pts = plan_to_global(plan, tuple(pose[:3]))
        run.plans.append((t, cmd, pts))
        steps = min(STEPS_PER_KEYFRAME, t_end - t)
        if planner.replay:
            _replay_expert(scene, ego, accel, t + 1, t + steps)
        else:
            ego[t + 1:t + steps + 1], accel[t + 1:t + steps + 1] = track(pose, pts, steps, limits, gains)
        c3 = time.perf_counter()
        if agents_mode == "reactive":
            cx, cy = centre_from_rear(*pose[:3])
            react(tracks, log, scene.movers, t, ego_prediction(cx, cy, float(pose[2]), float(pose[3]), n_pred), steps)
        timing["planner"] += c2 - c1
        timing["tracker"] += c3 - c2
        timing["agents"] += time.perf_counter() - c3
        run.ticks += 1
    return run
