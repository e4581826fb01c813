"""Recovery clips: short scenes that start off the expert's pose and drive back onto its route
(issue 31 item 3, the data-side lever of ChauffeurNet and SimScale, synthetic worlds only).

A planner trained on logged keyframes only ever sees the ego on the expert's path; closed loop it
drifts off it and does not steer back (docs/ladder/results.md: off-road on curves is the first
failure). A recovery clip gives it labelled states off the path:

1. a start: keyframe ``k0`` of a train scene, the expert's logged rear-axle pose moved sideways by
   ``d`` m and turned by ``psi`` (:func:`coirl.sim.command.offset_pose`; ``|d|`` uniform in
   ``lateral_m``, ``|psi|`` uniform in ``yaw_deg``, each sign drawn);
2. the drive back: from there the closed loop (:func:`coirl.sim.loop.run_scene`) with the tracked
   expert as the planner: every 0.5 s the plan is the expert's logged lidar positions 0.5..3 s
   ahead (its route, at the log's own progress: the world's driver sets the speed), and the
   simulator's tracker follows it, so the ego converges onto the route within its steering and
   acceleration limits. The other road users replay their logs;
3. the clip: ``keyframes`` keyframes from ``k0`` of that drive, rendered and annotated as the
   world renders any keyframe (:func:`coirl.datamodules.synth.generate.keyframe_record`), and
   written as a scene of its own (``<scene>-recovery-<j>``) in the train split. The imitation
   label of a clip keyframe is what the prepared cache reads from its ego poses: the recovery
   drive itself.

A clip whose drive overlaps an agent or leaves the drivable area
(:func:`coirl.datamodules.synth.expert.verify_expert`) is redrawn up to ``attempts`` times and
dropped after that (the world's meta counts the drops). Draws come from their own generator
(``plan.seed``, :data:`RECOVERY_STREAM`, clip index), so the scenes a world shares with its
preset without recovery are bit-identical.

The first keyframe of a clip is a scene start (no history, no T-3 frame), as in any scene; from
its second keyframe on the history is the recovery itself.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from coirl.datamodules.synth.expert import verify_expert
from coirl.datamodules.synth.frames import centre_from_rear
from coirl.datamodules.synth.traffic import Traj

RECOVERY_STREAM = 104729  # the clips' own generator stream, beside the scene's seed
RECOVERY_T0_US = 20_000_000  # clip j of a scene starts 20 s + j x slot after the scene's first timestamp
RECOVERY_SLOT_US = 8_000_000
SCENE_SLOT_US = 100_000_000  # scenes are this far apart (plan_scenes' timestamp0)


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
        if self.keyframes * 500_000 > RECOVERY_SLOT_US:
            raise ValueError(f"recovery.keyframes {self.keyframes}: a clip is at most {RECOVERY_SLOT_US // 500_000} keyframes")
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


def centre_traj(ego: np.ndarray, first: int, last: int) -> Traj:
    """The ego's box-centre :class:`Traj` over steps ``first..last`` of rear-axle states ``ego [N, 5]``."""
    st = ego[first:last + 1]
    cx, cy = zip(*(centre_from_rear(float(x), float(y), float(yaw)) for x, y, yaw in st[:, :3]))
    n = len(st)
    from coirl.geometry import EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH

    return Traj(np.asarray(cx), np.asarray(cy), st[:, 2].copy(), st[:, 3].copy(), np.zeros(n), np.ones(n, bool),
                (EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT), 0)


def recovery_drive(scene, k0: int, d: float, psi: float) -> np.ndarray:
    """Rear-axle states ``[N, 5]`` of the tracked expert from keyframe ``k0`` of ``scene`` (a
    :class:`coirl.sim.scenes.SimScene`), started ``d`` m sideways and ``psi`` rad turned off the
    logged pose, the agents on their logs (NaN before ``k0``'s step is the log)."""
    from coirl.sim.loop import run_scene
    from coirl.sim.planners import expert_planner

    return run_scene(scene, expert_planner(tracked=True), "log", first_keyframe=k0, start_offset=(d, psi)).ego


def recovery_clips(plan, sim, sr, root, spec: RecoverySpec, keyframe_record) -> list[dict]:
    """The recovery clips of one train scene: each a record of the form
    :func:`coirl.datamodules.synth.generate.generate_scene` returns (its ``plan`` the clip's), files
    written under ``root``, plus ``recovery`` (the base scene, the start, the attempts).

    Args:
        plan: the scene's :class:`~coirl.datamodules.synth.generate.ScenePlan`.
        sim: its :class:`~coirl.datamodules.synth.generate.SceneSimulation`.
        sr: its renderer (:func:`coirl.datamodules.synth.render_setup.scene_renderer`).
        keyframe_record: the generator's keyframe writer (passed in: this module is imported by it).
    """
    from coirl.datamodules.synth.generate import STEPS_PER_KEYFRAME, keyframe_timestamp
    from coirl.sim.scenes import SimScene

    spec.check(plan.keyframes)
    scene = SimScene(plan.name, plan, sim.world, sim.expert, sim.ego.path, sim.agents, sim.movers, list(sim.events),
                     list(sim.ego.tags), "train")
    out = []
    for j in range(spec.clips_per_scene):
        rng = np.random.default_rng([plan.seed, RECOVERY_STREAM, j])
        problems: list[str] = []
        for attempt in range(spec.attempts):
            k0, d, psi = draw_start(rng, spec, plan.keyframes)
            ego = recovery_drive(scene, k0, d, psi)
            t0, t1 = k0 * STEPS_PER_KEYFRAME, (k0 + spec.keyframes - 1) * STEPS_PER_KEYFRAME
            agents = [_window(a, t0, t1) for a in sim.agents]
            problems = verify_expert(centre_traj(ego, t0, t1), agents, sim.world.drivable)
            if not problems:
                break
        else:
            out.append({"dropped": True, "recovery": {"of": plan.name, "clip": j, "problems": problems}})
            continue
        clip = replace(plan, name=f"{plan.name}-recovery-{j}", keyframes=spec.keyframes,
                       timestamp0=plan.timestamp0 + RECOVERY_T0_US + j * RECOVERY_SLOT_US, events=[],
                       extra={"recovery_of": plan.name})
        frames = [keyframe_record(root, clip.name, keyframe_timestamp(clip, kf), (k0 + kf) * STEPS_PER_KEYFRAME,
                                  tuple(ego[(k0 + kf) * STEPS_PER_KEYFRAME, :3]), sim.agents, sim.movers, sr)
                  for kf in range(spec.keyframes)]
        desc = (f"city={plan.location}; route={plan.route}; recovery of {plan.name} from keyframe {k0}: "
                f"{d:+.2f} m, {math.degrees(psi):+.1f} deg")
        out.append({"plan": asdict(clip), "frames": frames, "map_layers": {}, "description": desc, "attempts": 1,
                    "errors": [], "events": [], "ego_tags": ["recovery"],
                    "recovery": {"of": plan.name, "clip": j, "first_keyframe": k0, "lateral_m": d, "yaw_rad": psi,
                                 "attempts": attempt + 1}})
    return out


def _window(a: Traj, t0: int, t1: int) -> Traj:
    """Agent ``a`` over steps ``t0..t1``."""
    s = slice(t0, t1 + 1)
    return Traj(a.x[s], a.y[s], a.yaw[s], a.v[s], a.s[s], a.present[s], a.size, a.horizon_steps)
