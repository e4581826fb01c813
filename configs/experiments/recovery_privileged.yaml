# Recovery clips with perfect perception (issue 31, item 3): the privileged planner sees the
# drivable area and the agents in its own frame, so a start off the route is in its input; does it
# learn the clips' drive back where the camera planner did not (docs/recovery/results.md)?
#   coirl experiments --plan configs/experiments/recovery_privileged.yaml --out docs/recovery_privileged [--shard I/N] -- --num_threads 1
# Added after docs/recovery's development-world results and diagnostics (camera LAW recovery steered
# back from the offset starts in 2 % and 6 % of the scenes, as camera LAW in the ladder): a plan of its
# own, so that docs/recovery's named comparisons and final world stay as they were named. Development
# world only (no final world: this session's time), so its figures are development figures, not claims.
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2, 3, 4]
common: [configs/experiments/demo_cpu.yaml, configs/experiments/ladder_budget.yaml]
test_world: {dataroot: data/synth-dev, seed: 101, split: all, open_loop: false}
sim: {scenes: all, agents: log, baselines: [expert, expert_tracked, cv]}
reuse:  # trained and driven by the ladder with this spec
  - from: docs/ladder
    rows: {privileged LAW ego status: privileged LAW ego status}
runs:
  - {name: privileged LAW ego status, config: configs/law.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history]}
  - {name: privileged LAW ego status recovery, config: configs/law.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history,
            --data.dataroot, data/synth-demo-recovery, --data.synth_preset, demo_recovery]}
ladder:
  rows: [expert, expert_tracked, privileged LAW ego status, privileged LAW ego status recovery, cv]
  comparisons:  # named before any run
    - {label: what recovery clips add to the privileged imitation planner, a: privileged LAW ego status recovery, b: privileged LAW ego status}
  diagnostics:
    row: privileged LAW ego status recovery
    seeds: [0, 1, 2]
    variants:
      - {name: start 0.75 m left and 4 degrees, args: ["--start_offset=0.75,4"]}
      - {name: start 0.75 m right and -4 degrees, args: ["--start_offset=-0.75,-4"]}
sections: [caveats, ladder, ladder_verdicts, diagnostics, notes, training]
caveats:
  - "Budget: 300 iterations of batch 8 (configs/experiments/ladder_budget.yaml, the ladder's). With the clips the train split has more keyframes, so at the same budget the recovery row sees each logged keyframe less often."
  - "Development world only: this plan drives no final world, so a difference here is a development figure, not a claim."
notes: |
  Machine and code. The recovery row: this project's 2-core AMD EPYC (KVM, AVX2, no AVX-512) of 2026-12-22, no
  GPU, one run at a time with --num_threads 1, training code of commit 89820fe (the run of seed 0 was
  restarted from scratch after the first attempt died on an import during that commit's refactor). Its
  control, "privileged LAW ego status", is the ladder's: trained and driven on 2026-12-21 (2-core AMD EPYC with
  AVX-512, commit 279e12a), reused with the same spec.

  Reading. With perfect perception the clips do not help either: the recovery row scores 0.058 against 0.104
  (p = 0.056 before the correction, 0.167 after it), and from the offset starts it steers back in 5 % and 8 %
  of the 168 scene runs; averaged over them, its offset on the start's side grows from 0.85 m to 2.73 m (left)
  and 2.26 m (right) 3 s later. The privileged planner sees the drivable area in its own frame, so the offset is
  in its input; that it still does not turn back points at the clips (their first keyframes carry no history)
  or at the budget, not at perception.
