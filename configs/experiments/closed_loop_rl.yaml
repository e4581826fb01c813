# RL on the states the planner reaches (issue 31, item 4): NOT RUN YET (it is ~90 runs; the issue's note
# says what ran). Run, then drive the final world once every choice is made:
#   coirl experiments --plan configs/experiments/closed_loop_rl.yaml --out docs/closed_loop_rl [--shard I/N]
#   coirl experiments --plan configs/experiments/closed_loop_rl.yaml --out docs/closed_loop_rl --final
# Rows: LAW, CoIRL-AD (H = 1), the combination row (demo_plus.yaml), each switch alone on top of it
# (multi-step imagination H = 2; the PDM score as the reward), both together, and each combination row's
# control: the same with model.policy_gradient false (one change: beta and every other value kept).
# Both perception settings; 5 seeds; the ladder's budget; closed loop on the development world.
# The privileged rows read the ego's velocities (model.ego_status history): without them privileged LAW
# did not learn at this budget (docs/ladder/results.md, its added row).
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2, 3, 4]
common: [configs/experiments/demo_cpu.yaml, configs/experiments/ladder_budget.yaml]
test_world: {dataroot: data/synth-dev, seed: 101, split: all, open_loop: false}
final_world: {dataroot: data/synth-final, seed: 202}
sim: {scenes: all, agents: log, baselines: [expert, expert_tracked, cv]}
runs:
  - {name: camera LAW, config: configs/law.yaml}
  - {name: camera CoIRL-AD, config: configs/coirl.yaml}
  - {name: camera combination, config: configs/demo_plus.yaml}
  - {name: camera combination control, config: configs/demo_plus.yaml, args: [--model.policy_gradient, "false"]}
  - {name: camera combination H2, config: configs/demo_plus.yaml, args: [--model.imagination_horizon, "2"]}
  - {name: camera combination H2 control, config: configs/demo_plus.yaml,
     args: [--model.imagination_horizon, "2", --model.policy_gradient, "false"]}
  - {name: camera combination pdm, config: configs/demo_plus.yaml, args: [--model.reward.kind, pdm]}
  - {name: camera combination pdm control, config: configs/demo_plus.yaml,
     args: [--model.reward.kind, pdm, --model.policy_gradient, "false"]}
  - {name: camera combination H2 pdm, config: configs/demo_plus.yaml,
     args: [--model.imagination_horizon, "2", --model.reward.kind, pdm]}
  - {name: camera combination H2 pdm control, config: configs/demo_plus.yaml,
     args: [--model.imagination_horizon, "2", --model.reward.kind, pdm, --model.policy_gradient, "false"]}
  - {name: privileged LAW, config: configs/law.yaml, args: &priv [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history]}
  - {name: privileged CoIRL-AD, config: configs/coirl.yaml, args: *priv}
  - {name: privileged combination, config: configs/demo_plus.yaml, args: *priv}
  - {name: privileged combination control, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history, --model.policy_gradient, "false"]}
  - {name: privileged combination H2 pdm, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history,
            --model.imagination_horizon, "2", --model.reward.kind, pdm]}
  - {name: privileged combination H2 pdm control, config: configs/demo_plus.yaml,
     args: [--model.perception, privileged, --data.num_past_frames, "0", --model.motion, none, --model.ego_status, history,
            --model.imagination_horizon, "2", --model.reward.kind, pdm, --model.policy_gradient, "false"]}
ladder:
  rows: [expert_tracked, camera LAW, camera CoIRL-AD, camera combination, camera combination control,
         camera combination H2, camera combination H2 control, camera combination pdm, camera combination pdm control,
         camera combination H2 pdm, camera combination H2 pdm control, privileged LAW, privileged CoIRL-AD,
         privileged combination, privileged combination control, privileged combination H2 pdm,
         privileged combination H2 pdm control, cv]
  # named before any run: each RL row against LAW of its perception, and against its own control
  comparisons:
    - {label: the combination against LAW (cameras), a: camera combination H2 pdm, b: camera LAW}
    - {label: RL's gradient in the combination with both switches (cameras), a: camera combination H2 pdm, b: camera combination H2 pdm control}
    - {label: the combination against LAW (privileged), a: privileged combination H2 pdm, b: privileged LAW}
    - {label: RL's gradient in the combination with both switches (privileged), a: privileged combination H2 pdm, b: privileged combination H2 pdm control}
sections: [caveats, ladder, ladder_verdicts, ladder_final, notes, planners, training]
caveats:
  - This plan has not been run; its document does not exist yet.
