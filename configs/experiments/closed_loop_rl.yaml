# RL on the states the planner reaches (issue 31, item 4), in the form this project's 2-core CPU
# could run in two sittings (the Caveats and Notes of the document say what was cut and why):
#   coirl experiments --plan configs/experiments/closed_loop_rl.yaml --out docs/closed_loop_rl [--shard I/N] -- --num_threads 1
#   coirl experiments --plan configs/experiments/closed_loop_rl.yaml --out docs/closed_loop_rl --final [--shard I/N]
# Rows: LAW, CoIRL-AD (H = 1) and the combination row (demo_plus.yaml), trained by the ladder of
# issue 30 with the same spec and reused from docs/ladder; the combination with both switches of
# issue 31 (multi-step imagination H = 2 and the PDM score as the reward), and with each switch
# alone; privileged CoIRL-AD at H = 1; each RL row's control (the same with model.policy_gradient
# false: one change, beta and every other value kept); both perception settings; 5 seeds; the
# ladder's budget; closed loop on the development world, then the goal's rows once on the final world.
# The privileged rows read the ego's velocities (model.ego_status history): without them privileged
# LAW did not learn at this budget (docs/ladder/results.md, its added row).
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2, 3, 4]
order: rows
common: [configs/experiments/demo_cpu.yaml, configs/experiments/ladder_budget.yaml]
test_world: {dataroot: data/synth-dev, seed: 101, split: all, open_loop: false}
final_world: {dataroot: data/synth-final, seed: 202,
              rows: [camera LAW, camera combination H2 pdm, privileged LAW, privileged combination H2 pdm]}
sim: {scenes: all, agents: log, baselines: [expert, expert_tracked, cv]}
reuse:
  - from: docs/ladder
    rows: {camera LAW: camera LAW, camera CoIRL-AD: camera CoIRL-AD, camera combination: camera combination,
           privileged LAW: privileged LAW ego status}
runs:
  - {name: camera LAW, config: configs/law.yaml}
  - {name: camera CoIRL-AD, config: configs/coirl.yaml}
  - {name: camera combination, config: configs/demo_plus.yaml}
  - {name: camera combination H2 pdm, config: configs/demo_plus.yaml,
     args: [--model.imagination_horizon, "2", --model.reward.kind, pdm]}
  - {name: camera combination H2 pdm control, config: configs/demo_plus.yaml,
     args: [--model.imagination_horizon, "2", --model.reward.kind, pdm, --model.policy_gradient, "false"]}
  - {name: privileged LAW, config: configs/law.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history]}
  - {name: privileged combination H2 pdm, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history,
            --model.imagination_horizon, "2", --model.reward.kind, pdm]}
  - {name: privileged combination H2 pdm control, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history,
            --model.imagination_horizon, "2", --model.reward.kind, pdm, --model.policy_gradient, "false"]}
  # added 2026-12-22, after the rows above and the final world (these are not driven on it): each
  # switch alone on top of the combination, and privileged CoIRL-AD at H = 1 with its control.
  # `order: rows` trained them row by row in this order; the rows the sitting did not reach were
  # dropped from the plan (the caveats name them).
  - {name: privileged combination H2, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history, --model.imagination_horizon, "2"]}
  - {name: privileged combination H2 control, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history, --model.imagination_horizon, "2", --model.policy_gradient, "false"]}
  - {name: privileged combination pdm, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history, --model.reward.kind, pdm]}
  - {name: privileged combination pdm control, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history, --model.reward.kind, pdm, --model.policy_gradient, "false"]}
  - {name: camera combination H2, config: configs/demo_plus.yaml, args: [--model.imagination_horizon, "2"]}
  - {name: camera combination H2 control, config: configs/demo_plus.yaml,
     args: [--model.imagination_horizon, "2", --model.policy_gradient, "false"]}
  - {name: camera combination pdm, config: configs/demo_plus.yaml, args: [--model.reward.kind, pdm]}
  - {name: camera combination pdm control, config: configs/demo_plus.yaml,
     args: [--model.reward.kind, pdm, --model.policy_gradient, "false"]}
  - {name: privileged CoIRL-AD, config: configs/coirl.yaml, args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history]}
  - {name: privileged CoIRL-AD control, config: configs/coirl.yaml, args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history, --model.policy_gradient, "false"]}
ladder:
  rows: [expert, expert_tracked, camera LAW, camera CoIRL-AD, camera combination, camera combination H2 pdm,
         camera combination H2 pdm control, privileged LAW, privileged combination H2 pdm,
         privileged combination H2 pdm control, privileged combination H2, privileged combination H2 control,
         privileged combination pdm, privileged combination pdm control, camera combination H2,
         camera combination H2 control, camera combination pdm, camera combination pdm control,
         privileged CoIRL-AD, privileged CoIRL-AD control, cv]
  # named before any run: the RL row with both switches against LAW of its perception and against its control
  comparisons:
    - {label: the combination against LAW (cameras), a: camera combination H2 pdm, b: camera LAW}
    - {label: RL's gradient in the combination with both switches (cameras), a: camera combination H2 pdm, b: camera combination H2 pdm control}
    - {label: the combination against LAW (privileged), a: privileged combination H2 pdm, b: privileged LAW}
    - {label: RL's gradient in the combination with both switches (privileged), a: privileged combination H2 pdm, b: privileged combination H2 pdm control}
    # named 2026-12-22, before any of their runs, after the four above had been read on both worlds
    # (with three more, of rows the sitting did not reach: the caveats name them)
    - {label: "RL's gradient, H = 2 alone, privileged", a: privileged combination H2, b: privileged combination H2 control}
    - {label: "RL's gradient, the PDM reward alone, privileged", a: privileged combination pdm, b: privileged combination pdm control}
    - {label: "RL's gradient, H = 2 alone, cameras", a: camera combination H2, b: camera combination H2 control}
    - {label: "RL's gradient, the PDM reward alone, cameras", a: camera combination pdm, b: camera combination pdm control}
    - {label: "RL's gradient, CoIRL-AD at H = 1, privileged", a: privileged CoIRL-AD, b: privileged CoIRL-AD control}
  # the issue's goal, judged once on the final world (coirl/experiments/goal_report.py)
  goal:
    - {label: cameras, candidate: camera combination H2 pdm, law: camera LAW}
    - {label: privileged, candidate: privileged combination H2 pdm, law: privileged LAW}
  controls:
    - {row: camera combination H2 pdm, control: camera combination H2 pdm control}
    - {row: privileged combination H2 pdm, control: privileged combination H2 pdm control}
    - {row: privileged combination H2, control: privileged combination H2 control}
    - {row: privileged combination pdm, control: privileged combination pdm control}
    - {row: camera combination H2, control: camera combination H2 control}
    - {row: camera combination pdm, control: camera combination pdm control}
    - {row: privileged CoIRL-AD, control: privileged CoIRL-AD control}
sections: [caveats, notes, ladder, ladder_verdicts, ladder_account, ladder_final, ladder_goal, training]
caveats:
  - "Rows of issue 31's item 4 not in this plan (not trained): the combination at H = 1 with privileged perception, and the controls of three H = 1 rows (camera CoIRL-AD, camera combination, privileged combination). They were named on 2026-12-22 with the rows added then, and dropped with their comparisons because the session ended before they were trained, not because of any result."
  - "Budget: 300 iterations of batch 8 for every row (configs/experiments/ladder_budget.yaml: half the demo's, about 2.2 epochs of the demo world's 137 iterations): a closed-loop figure here says what this budget gives, not what the method can reach."
notes: |
  Two sittings, two machines. The first eight rows (camera LAW to privileged combination H2 pdm control) come
  from 2026-12-21: reused from docs/ladder, or trained then by this plan, on the project's 2-core AMD EPYC with
  AVX-512. Then, once, the goal's four rows and the baselines were driven on the final world. The other ten
  rows (privileged combination H2 to privileged CoIRL-AD control) were added on 2026-12-22 and trained on the
  project's 2-core AMD EPYC without AVX-512 (AVX2). By then the first rows' results had been read on both
  worlds. The five comparisons of those rows against their controls were named in the plan (commit 0966c6a)
  before any of their runs. They enlarge the Holm family, which only makes every corrected p larger. They are
  development-world figures only: the final world is not driven again. The same commit named four more rows
  (see Caveats). The session ended before they were trained, so they were dropped from the plan with their
  comparisons; that was decided by the clock, not by any result.

  Training code of the added rows: cff6953 and 0685f1f. The only change to the training path between the two is
  coirl/export.py's ONNX writer, which neither coirl fit nor the simulator's planner calls. The stamp
  cff6953+dirty: that change was uncommitted in the tree when that run started. The other +dirty stamps
  belong to rows reused from docs/ladder, whose document explains them.
