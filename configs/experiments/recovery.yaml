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
  # added after the runs of seeds 0-3 had been driven on the development world (see choices): does the
  # recovery row steer back from the ladder's offset starts (camera LAW of the ladder: 2 % and 6 %)?
  diagnostics:
    row: camera LAW recovery
    seeds: [0, 1, 2]
    variants:
      - {name: start 0.75 m left and 4 degrees, args: ["--start_offset=0.75,4"]}
      - {name: start 0.75 m right and -4 degrees, args: ["--start_offset=-0.75,-4"]}
choices:
  - chose: the diagnostic runs of camera LAW recovery from the ladder's two offset starts, added to the plan
    from: the development-world sims of seeds 0-3 of the four rows, while seed 4 trained
    read: [test_world]
    note: >-
      Read: the development world's closed-loop PDMS per seed, which showed no clear gain of either recovery row.
      The diagnostics ask the question the clips were built for (does the planner steer back from a start off
      the route?). They join the correction family of the Verdicts, which can only raise the named comparisons'
      corrected p; they change no row and no comparison.
sections: [caveats, ladder, ladder_verdicts, diagnostics, ladder_final, ladder_goal, choices, notes, training]
caveats:
  - "Budget: 300 iterations of batch 8 for both rows (configs/experiments/ladder_budget.yaml, the ladder's): a closed-loop figure here says what this budget gives, not what the method can reach. With the clips the train split has more keyframes, so at the same budget the recovery row sees each logged keyframe less often."
  - "The clips exist only in synthetic worlds: re-rendering the cameras at a displaced pose needs the world's generator (real nuScenes logs cannot be re-rendered)."
notes: |
  Machine and code. Every run of the three rows trained here: this project's 2-core AMD EPYC (KVM, AVX2, no
  AVX-512) of 2026-12-22, no GPU, two runs at a time with --num_threads 1, training code of commit 61fab5e. The
  stamps 61fab5e+dirty: while those runs trained, the tree held the lazy import of the DataModule in
  datamodules/__init__.py (committed in 89820fe; it changes when Lightning is imported, not what is computed)
  and, for a few minutes each, mutation checks of tests/test_recovery.py in datamodules/synth/generate.py,
  datamodules/synth/recovery.py and coirl/sim/scenes.py (code that writes a world or opens one for the
  simulator; the worlds already existed, and the development world holds no clips). The row "camera
  combination" is the ladder's: trained and driven on the development world on 2026-12-21 (2-core AMD EPYC
  with AVX-512, commits b742127 / 279e12a), reused here with the same spec; the final world does not drive it.
  The recovery world data/synth-demo-recovery was written by 61fab5e; a 4-scene world of the same preset
  written by 89820fe (the code after its refactor) is byte-identical to one written by 61fab5e.

  Worlds. The development world decided one thing, the diagnostic runs (Choices). The final world (seed 303)
  was generated by the --final call after every run had finished, and no choice read it.

  Reading. The clips do not make either planner drive. On the development world both differences are within
  the seed spread; on the final world both recovery rows score below camera LAW (0.059 and 0.051 against
  0.119), the combination with clips significantly so after Holm over 5, and its open-loop L2 is 0.126 m
  worse than LAW's. From the ladder's offset starts (0.75 m and 4 degrees), camera LAW recovery steers back in
  2 % and 6 % of the 168 scene runs, the shares camera LAW had in the ladder; averaged over those runs, its
  offset on the start's side grows from 0.85 m to 2.66 m (left start) and 2.83 m (right start) 3 s later,
  against camera LAW's 3.01 m and 2.53 m in the ladder. The planner keeps its heading error as if it had not
  seen the offset. Not measured, two candidate reasons: a clip's first keyframe, the one furthest off the
  route, is a scene start (no history, no T-3 frame), unlike any state the planner meets in closed loop; and
  at this budget the planners' open-loop L2 (about 2 m at 3 s, averaged over horizons) is larger than the
  offsets the clips label.
