# Does what the RL actor learns reach the deployed planner? (issue 24) Run:
#   coirl experiments --plan configs/experiments/rl.yaml --out docs
# Every row gets the demo's size and budget (configs/experiments/demo_cpu.yaml) on the demo world,
# 3 seeds, and is then tested on a second world it never saw (the demo preset with seed 1: open
# loop on all 56 scenes, coirl sim on its 14 validation scenes). The test world decides nothing:
# validation is for the curves and the competitions' held-out scenes.
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2]
common: [configs/experiments/demo_cpu.yaml]
test_world: {dataroot: data/synth-demo-test, seed: 1, split: all}
sim: {scenes: val, agents: log}
runs:
  # the IL baseline to beat: LAW, no mask
  - {name: LAW, config: configs/law.yaml}
  # the paper's settings (inverse masks, the release's score on the training batches, k = 100, 1 / 10)
  - {name: CoIRL-AD, config: configs/coirl.yaml}
  # the paper's competition scores and decides but never exchanges: CoIRL-AD w/o comp, instrumented
  - {name: observer, config: configs/coirl.yaml, args: [--competition.mode, observe]}
  # is the RL actor's early collision gain the reward's information? the collision term off
  - {name: observer no collision, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.reward.collision, "false"]}
  # the imitation reward on displacements (the release score's term) instead of positions
  - {name: observer displacement imitation, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.reward.imitation_on, displacement]}
  # part 2, each mechanism alone on the observer: sigma with a gradient at its floor
  - {name: observer sigma offset, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.sigma_bound, offset]}
  # a collision penalty that does not fade with the horizon
  - {name: observer collision penalty, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.reward.collision_mode, penalty]}
  # a critic that knows something: the world model also learns the RL actor's tokens, the critic
  # learns on imagined states
  - {name: observer trained critic, config: configs/coirl.yaml,
     args: [--competition.mode, observe, --model.wm_on_rl, "true", --model.critic_on_imagined, "true"]}
  # the paper's group size G = 32 (the demo's is 8)
  - {name: observer G32, config: configs/coirl.yaml, args: [--competition.mode, observe, --model.group_size, "32"]}
  # the paper's competition exchanging the whole decision path (waypoint attention too)
  - {name: CoIRL-AD decision path, config: configs/coirl.yaml, args: [--competition.exchange, decision_path]}
  # the acting competition: position L2 on 3 held-out scenes (the demo), the whole decision path
  - {name: acting comp, config: configs/demo.yaml, args: [--competition.exchange, decision_path]}
  # the second-imitator control: an RL actor with no policy gradient and a strong BC term, the same
  # acting competition: picking the better of two imitators, no RL information
  - {name: second imitator, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --model.pg_estimator, release, --model.beta, "1.0"]}
  # a score that can see what RL learns: the training reward on the held-out scenes
  - {name: reward-holdout comp, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --competition.score, reward]}
  # both actors with no mask (as LAW), the acting competition: against LAW directly
  - {name: no mask acting comp, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --causal_mask.il, none, --causal_mask.rl, none]}
  # stage 2, the combination of what helped (chosen from seeds 0-1 of the rows above): both actors
  # unmasked, the acting competition exchanging the whole decision path, imitation on displacements
  # in the reward (the RL actor's L2 stays near the IL actor's) and the paper's G = 32
  - {name: combination, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --causal_mask.il, none, --causal_mask.rl, none,
            --model.reward.imitation_on, displacement, --model.group_size, "32"]}
  # its second-imitator control: the same, with an RL actor that has no policy gradient and a strong
  # BC term (no RL information)
  - {name: combination imitator, config: configs/demo.yaml,
     args: [--competition.exchange, decision_path, --causal_mask.il, none, --causal_mask.rl, none,
            --model.reward.imitation_on, displacement, --model.group_size, "32",
            --model.pg_estimator, release, --model.beta, "1.0"]}
rl_report:  # the rows the report's RL sections compare
  baseline: LAW
  observer: observer
  mechanisms: [observer no collision, observer displacement imitation, observer sigma offset,
               observer collision penalty, observer trained critic, observer G32]
  goal_rows: [CoIRL-AD, CoIRL-AD decision path, acting comp, second imitator, reward-holdout comp,
              no mask acting comp, combination, combination imitator]
  control: [{rl: acting comp, imitator: second imitator}, {rl: combination, imitator: combination imitator}]
claims:
  - {claim: CoIRL-AD beats LAW in-city, model: CoIRL-AD, baseline: LAW}
baselines:
  LAW: [CoIRL-AD, observer, CoIRL-AD decision path, acting comp, second imitator, reward-holdout comp,
        no mask acting comp, combination, combination imitator]
notes: |
  (written after the runs: see docs/results.md)
