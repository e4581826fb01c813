"""The planners the closed loop can drive: each maps a planning context to a plan ``[n, 2]``
(per-step displacements, lidar frame, 0.5 s apart), which the tracker then follows.

==============  =========================================================================
model           the checkpoint's deployed actor: :class:`coirl.export.DeployedPlanner`,
                the module's own Planner on the simulator's batch
expert          replays the expert's logged trajectory exactly (no tracker): the
                simulator's own check (zero collisions, full compliance, progress 1)
expert_tracked  the expert's logged future from the current pose, through the tracker
                (measures what the tracker alone costs)
cv              constant velocity from the ego's closed-loop history (``baselines.constant_velocity``)
mean            the per-command mean trajectory of the train split (``baselines.mean_per_command``)
==============  =========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from coirl.baselines import constant_velocity, mean_per_command

PLANNERS = ("model", "expert", "expert_tracked", "cv", "mean")
# DeployedPlanner input name -> the batch key the DataModule (and the simulator) gives it
INPUT_KEYS = {"img": "img", "img_past": "img_past", "lidar2img": "lidar2img", "cmd": "ego_fut_cmd",
              "ego_his": "ego_his_trajs"}


@dataclass
class Planner:
    """A planner: ``fn(ctx) -> [n, 2]`` float displacements; ``needs_images``: the loop renders
    the cameras and puts the DataModule-style batch in ``ctx["batch"]``; ``needs_privileged``: the
    batch also carries the agents and the drivable area (:func:`coirl.sim.batch.agent_keys`,
    :func:`coirl.sim.batch.drivable_bev`); ``replay``: the ego follows the expert's log instead of
    a plan (``expert``)."""

    name: str
    fn: Callable[[dict], np.ndarray]
    needs_images: bool = False
    replay: bool = False
    needs_privileged: bool = False


def model_planner(module) -> Planner:
    """The deployed actor of a :class:`coirl.module.CoIRLModule` (eval mode, no gradients): on the
    cameras through :class:`coirl.export.DeployedPlanner`; with ``model.perception`` privileged or
    blind, ``Planner.plan_batch`` on the simulator's batch of those keys."""
    from coirl.export import DeployedPlanner

    perception = getattr(module.planner, "perception", "cameras")
    if perception != "cameras":
        net = module.planner.eval()

        def plan(ctx: dict) -> np.ndarray:
            with torch.no_grad():
                return net.plan_batch(ctx["batch"])[net.deploy][0].double().numpy()

        return Planner("model", plan, needs_privileged=perception == "privileged")
    planner = DeployedPlanner(module.planner)

    def fn(ctx: dict) -> np.ndarray:
        b = ctx["batch"]
        with torch.no_grad():
            out = planner(*(b[INPUT_KEYS[k]] for k in planner.inputs))
        return out[0].double().numpy()

    return Planner("model", fn, needs_images=True)


def expert_planner(tracked: bool = False) -> Planner:
    """The expert: replayed (``tracked=False``) or its logged future through the tracker."""
    return Planner("expert_tracked" if tracked else "expert", lambda ctx: ctx["expert_plan"], replay=not tracked)


def cv_planner(n_steps: int = 6) -> Planner:
    """Constant velocity: the last closed-loop displacement repeated."""
    return Planner("cv", lambda ctx: constant_velocity(ctx["batch"]["ego_his_trajs"], n_steps)[0].double().numpy())


def mean_planner(table: torch.Tensor) -> Planner:
    """The mean trajectory of the command, ``table [3, n, 2]`` (right, left, straight)."""
    return Planner("mean", lambda ctx: mean_per_command(ctx["batch"]["ego_fut_cmd"], table)[0].double().numpy())
