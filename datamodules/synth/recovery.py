"""Recovery clips: short scenes that start off the expert's pose and drive back onto its route
(issue 31 item 3, the data-side lever of ChauffeurNet and SimScale, synthetic worlds only).

A planner trained on logged keyframes only ever sees the ego on the expert's path; closed loop it
drifts off it and does not steer back (docs/ladder/results.md: off-road on curves is the first
failure). A recovery clip gives it labelled states off the path:

1. a start: keyframe ``k0`` of a train scene, the expert's logged rear-axle pose moved sideways by
   ``d`` m and turned by ``psi`` (:func:`coirl.sim.expert.offset_pose`; ``|d|`` uniform in
   ``lateral_m``, ``|psi|`` uniform in ``yaw_deg``, each sign drawn);
2. the drive back (:func:`recovery_drive`): from there the closed loop's tracked expert, as
   :func:`coirl.sim.loop.run_scene` drives it: every 0.5 s the plan is the expert's logged lidar
   positions 0.5..3 s ahead (its route, at the log's own progress: the world's driver sets the
   speed, :func:`coirl.sim.expert.expert_plan`), and the simulator's tracker follows it, so the ego
   converges onto the route within its steering and acceleration limits. The other road users
   replay their logs;
3. the clip: ``keyframes`` keyframes from ``k0`` of that drive, rendered and annotated as the
   world renders any keyframe, and written as a scene of its own (``<scene>-recovery-<j>``) in the
   train split (:func:`coirl.datamodules.synth.generate.recovery_clips`). The imitation label of
   a clip keyframe is what the prepared cache reads from its ego poses: the recovery drive itself.

A clip whose drive overlaps an agent or leaves the drivable area
(:func:`coirl.datamodules.synth.expert.verify_expert`) is redrawn up to ``attempts`` times and
dropped after that (the world's meta counts the drops). Draws come from their own generator
(``plan.seed``, :data:`RECOVERY_STREAM`, clip index), so the scenes a world shares with its
preset without recovery are bit-identical.

The first keyframe of a clip is a scene start (no history, no T-3 frame), as in any scene; from
its second keyframe on the history is the recovery itself. Measured (docs/recovery/results.md):
at the ladder's budget the clips did not make camera or privileged LAW steer back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from coirl.datamodules.synth.expert import verify_expert
from coirl.datamodules.synth.frames import centre_from_rear, plan_to_global
from coirl.datamodules.synth.traffic import KEYFRAME_US, SCENE_SLOT_US, STEPS_PER_KEYFRAME, Traj
from coirl.geometry import EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH
from coirl.sim.expert import expert_plan, expert_rear_state, offset_pose
from coirl.sim.tracker import Gains, Limits, track

RECOVERY_STREAM = 104729  # the clips' own generator stream, beside the scene's seed
RECOVERY_T0_US = 20_000_000  # clip j of a scene starts 20 s + j x slot after the scene's first timestamp
RECOVERY_SLOT_US = 8_000_000


@dataclass(frozen=True)
class RecoverySpec:
    """How a world draws its recovery clips (a preset's ``recovery`` entry).

    Attributes:
        clips_per_scene: clips per train scene.
        keyframes: keyframes per clip (2 Hz); the first ``keyframes - 6`` have the full 3 s future.
        lateral_m: ``(low, high)`` of the start's sideways offset's magnitude, m.
        yaw_deg: ``(low, high)`` of the start's heading offset's magnitude, degrees.
        first_keyframe: the earliest keyframe of the scene a clip starts at.
        attempts: draws per clip before it is dropped.
    """

    clips_per_scene: int = 3
    keyframes: int = 9
    lateral_m: tuple[float, float] = (0.3, 1.2)
    yaw_deg: tuple[float, float] = (0.0, 6.0)
    first_keyframe: int = 2
    attempts: int = 4

    @classmethod
    def of(cls, entry: dict | None) -> "RecoverySpec | None":
        """The spec of a preset's ``recovery`` entry (None: no clips); ValueError naming a bad field."""
        if not entry:
            return None
        unknown = set(entry) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"recovery: unknown fields {sorted(unknown)}; known {sorted(cls.__dataclass_fields__)}")
        spec = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in entry.items()})
        spec.check()
        return spec

    def check(self, scene_keyframes: int | None = None) -> None:
        """ValueError naming the field that cannot give clips (for scenes of ``scene_keyframes``)."""
        if self.clips_per_scene < 1:
            raise ValueError(f"recovery.clips_per_scene must be >= 1, got {self.clips_per_scene}")
        if self.keyframes < 2:
            raise ValueError(f"recovery.keyframes must be >= 2, got {self.keyframes}")
        if RECOVERY_T0_US + self.clips_per_scene * RECOVERY_SLOT_US > SCENE_SLOT_US:
            raise ValueError(f"recovery.clips_per_scene {self.clips_per_scene}: at most "
                             f"{(SCENE_SLOT_US - RECOVERY_T0_US) // RECOVERY_SLOT_US} clips fit a scene's time slot")
        if self.keyframes * KEYFRAME_US > RECOVERY_SLOT_US:
            raise ValueError(f"recovery.keyframes {self.keyframes}: a clip is at most {RECOVERY_SLOT_US // KEYFRAME_US} keyframes")
        for name in ("lateral_m", "yaw_deg"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ValueError(f"recovery.{name} must be (low, high) with 0 <= low <= high, got {(lo, hi)}")
        if self.first_keyframe < 0 or self.attempts < 1:
            raise ValueError(f"recovery.first_keyframe must be >= 0 and recovery.attempts >= 1, got "
                             f"{self.first_keyframe}, {self.attempts}")
        if scene_keyframes is not None and self.first_keyframe + self.keyframes > scene_keyframes:
            raise ValueError(f"recovery: a clip of {self.keyframes} keyframes from keyframe {self.first_keyframe} does "
                             f"not fit a scene of {scene_keyframes} keyframes")


def draw_start(rng: np.random.Generator, spec: RecoverySpec, scene_keyframes: int) -> tuple[int, float, float]:
    """``(k0, d, psi)``: the clip's first keyframe, sideways offset (m, left positive) and heading
    offset (rad, counter-clockwise positive)."""
    k0 = int(rng.integers(spec.first_keyframe, scene_keyframes - spec.keyframes + 1))
    d = float(rng.uniform(*spec.lateral_m)) * (1.0 if rng.random() < 0.5 else -1.0)
    psi = math.radians(float(rng.uniform(*spec.yaw_deg))) * (1.0 if rng.random() < 0.5 else -1.0)
    return k0, d, psi


def centre_traj(ego: np.ndarray) -> Traj:
    """The ego's box-centre :class:`Traj` of rear-axle states ``ego [T, 5]``."""
    cx, cy = zip(*(centre_from_rear(float(x), float(y), float(yaw)) for x, y, yaw in ego[:, :3]))
    n = len(ego)
    return Traj(np.asarray(cx), np.asarray(cy), ego[:, 2].copy(), ego[:, 3].copy(), np.zeros(n), np.ones(n, bool),
                (EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT), 0)


def recovery_drive(sim, k0: int, d: float, psi: float, keyframes: int, limits: Limits = Limits(),
                   gains: Gains = Gains()) -> np.ndarray:
    """Rear-axle states ``[(keyframes - 1) x 5 + 1, 5]`` (x, y, yaw, v, wheel angle) at 10 Hz from
    keyframe ``k0`` of the scene ``sim`` (a :class:`~coirl.datamodules.synth.generate.SceneSimulation`
    or anything with its ``expert`` and the route as ``ego.path``): the tracked expert, started
    ``d`` m sideways and ``psi`` rad turned off the logged pose. ``tests/test_recovery.py`` checks
    it against :func:`coirl.sim.loop.run_scene` with the tracked expert and that start offset."""
    scene = SimpleNamespace(expert=sim.expert, route=sim.ego.path)
    t0, n = k0 * STEPS_PER_KEYFRAME, (keyframes - 1) * STEPS_PER_KEYFRAME
    ego = np.empty((n + 1, 5))
    ego[0] = offset_pose(expert_rear_state(scene, t0), d, psi)
    for k in range(keyframes - 1):
        i = k * STEPS_PER_KEYFRAME
        pose = ego[i]
        pts = plan_to_global(expert_plan(scene, pose, t0 + i), tuple(pose[:3]))
        ego[i + 1:i + STEPS_PER_KEYFRAME + 1], _ = track(pose, pts, STEPS_PER_KEYFRAME, limits, gains)
    return ego


def _window(a: Traj, t0: int, t1: int) -> Traj:
    """Agent ``a`` over steps ``t0..t1``."""
    s = slice(t0, t1 + 1)
    return Traj(a.x[s], a.y[s], a.yaw[s], a.v[s], a.s[s], a.present[s], a.size, a.horizon_steps)


def draw_clip(plan, sim, spec: RecoverySpec, j: int) -> tuple[dict, np.ndarray | None]:
    """Clip ``j`` of a train scene (``plan``, its simulation ``sim``): ``(info, ego)`` with the drive's
    rear-axle states ``ego`` (:func:`recovery_drive`) and ``info`` (the base scene, the clip's index,
    its first keyframe, offsets and attempts); ``ego`` None when every attempt overlapped an agent or
    left the drivable area (``info["problems"]`` says how the last one failed). ``spec`` is checked
    by the caller (:meth:`RecoverySpec.check` for the scene's keyframes)."""
    rng = np.random.default_rng([plan.seed, RECOVERY_STREAM, j])
    problems: list[str] = []
    for attempt in range(spec.attempts):
        k0, d, psi = draw_start(rng, spec, plan.keyframes)
        ego = recovery_drive(sim, k0, d, psi, spec.keyframes)
        t0 = k0 * STEPS_PER_KEYFRAME
        agents = [_window(a, t0, t0 + len(ego) - 1) for a in sim.agents]
        problems = verify_expert(centre_traj(ego), agents, sim.world.drivable)
        if not problems:
            return {"of": plan.name, "clip": j, "first_keyframe": k0, "lateral_m": d, "yaw_rad": psi,
                    "attempts": attempt + 1}, ego
    return {"of": plan.name, "clip": j, "problems": problems}, None
