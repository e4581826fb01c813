"""``coirl sim``: closed-loop evaluation of the deployed planner in the synthetic world.

The synthetic world keeps everything a closed loop needs in memory: its scenes are re-created
from their plans (:mod:`.scenes`), the six cameras are re-rendered at any ego pose with the
world's own renderer set-up, rig and frame maths (:mod:`.render`; ``datamodules/synth``'s
``render_setup``, ``rig``, ``frames``, never re-typed here), the planner's batch is built as the
DataModule builds it (:mod:`.batch`), the ego follows the plan with a kinematic bicycle model
(:mod:`.tracker`), the agents replay their logs or react (:mod:`.agents`), and every scene is
scored (:mod:`.metrics`, formulas in ``docs/closed_loop.md``). :mod:`.loop` is the loop,
:mod:`.cli` the command, :mod:`.gif` the animation.

Modules (one job each):

==========  ====================================================================
scenes      open a synthetic world, re-create a scene (map, agents, expert route)
render      the world's renderer at a closed-loop ego pose (JPEG as on disk)
batch       views, lidar2img, ego history and command exactly as the DataModule
command     the closed-loop command: route frame, ego frame or the log's; flip counts
tracker     kinematic bicycle model and its plan tracker (named limits)
decouple    diagnostics: the plan's path at the log's speed, or its speed on the log's path
planners    model (DeployedPlanner), expert, constant velocity, mean per command
agents      log replay and reactive agents (the world's car-following model)
metrics     collisions, drivable area, progress, TTC, comfort, PDM-style score
benchmark   means with bootstrap intervals over scenes and seeds, failure taxonomy
loop        the 2 Hz closed loop with 10 Hz sub-steps, the route's arc length
gif         animated BEV + front camera per scene
cli         ``coirl sim`` (argument checks, table, JSON)
==========  ====================================================================
"""
