# Recovery clips (issue 31, item 3: perturbed starts with recovery labels, synthetic world only).
# Does training on starts displaced from the expert's pose, with the drive back onto the route as
# the imitation label, make the imitation planner drive in closed loop?
#   coirl data synth --out data/synth-demo-recovery --preset demo_recovery
#   coirl experiments --plan configs/experiments/recovery.yaml --out docs/recovery [--shard I/N] -- --num_threads 1
#   coirl experiments --plan configs/experiments/recovery.yaml --out docs/recovery --final
# The training world of "camera LAW recovery" is the demo world (seed 0) with 3 recovery clips per
# train scene (preset demo_recovery, datamodules/synth/recovery.py): its scenes, and so its val and
# test keyframes, are the demo world's bit for bit; the clips add 9 keyframes each to the train
# split. Everything else is the ladder's camera LAW (docs/ladder): the same config, budget, seeds and
# development world, so each comparison below changes the training data alone. The combination row
# (demo_plus.yaml) is the ladder's, reused for the development world; the rows the final world
# drives are trained here, so that their checkpoints exist.
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2, 3, 4]
common: [configs/experiments/demo_cpu.yaml, configs/experiments/ladder_budget.yaml]
test_world: {dataroot: data/synth-dev, seed: 101, split: all, open_loop: false}
final_world: {dataroot: data/synth-final-recovery, seed: 303,
              rows: [camera LAW, camera LAW recovery, camera combination recovery]}
sim: {scenes: all, agents: log, baselines: [expert, expert_tracked, cv]}
reuse:  # its development-world results only: the final world drives the three rows trained here
  - from: docs/ladder
    rows: {camera combination: camera combination}
runs:  # in this order two shards (jobs j % 2) get about equal work: LAW and LAW recovery, the combination rows
  - {name: camera LAW, config: configs/law.yaml}
  - {name: camera combination recovery, config: configs/demo_plus.yaml,
     args: [--data.dataroot, data/synth-demo-recovery, --data.synth_preset, demo_recovery]}
  - {name: camera LAW recovery, config: configs/law.yaml,
     args: [--data.dataroot, data/synth-demo-recovery, --data.synth_preset, demo_recovery]}
  - {name: camera combination, config: configs/demo_plus.yaml}
ladder:
  rows: [expert, expert_tracked, camera LAW, camera LAW recovery, camera combination, camera combination recovery, cv]
  # named before any run
  comparisons:
    - {label: what recovery clips add to the imitation planner (LAW), a: camera LAW recovery, b: camera LAW}
    - {label: what recovery clips add to CoIRL-AD's combination row, a: camera combination recovery, b: camera combination}
  # the issue's goal with the cameras, judged once on the final world (coirl/experiments/goal_report.py)
  goal:
    - {label: cameras, candidate: camera combination recovery, law: camera LAW}
sections: [caveats, ladder, ladder_verdicts, ladder_final, ladder_goal, training]
caveats:
  - "Budget: 300 iterations of batch 8 for both rows (configs/experiments/ladder_budget.yaml, the ladder's): a closed-loop figure here says what this budget gives, not what the method can reach. With the clips the train split has more keyframes, so at the same budget the recovery row sees each logged keyframe less often."
  - "The clips exist only in synthetic worlds: re-rendering the cameras at a displaced pose needs the world's generator (real nuScenes logs cannot be re-rendered)."
