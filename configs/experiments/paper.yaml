# The paper's rows on the synthetic demo world, at the demo's model size and budget
# (issue "Fresh results"). Run: coirl experiments --plan configs/experiments/paper.yaml --out docs
# Every row gets configs/experiments/demo_cpu.yaml (the demo's model, data and 600 iterations,
# validation every 120); rows differ only in their own config and args, as in the paper's tables.
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2]
common: [configs/experiments/demo_cpu.yaml]
runs:
  - {name: LAW, config: configs/law.yaml}
  # the paper's competition: k = 100, thresholds 1 / 10, the release's score on the training batches
  - {name: CoIRL-AD, config: configs/coirl.yaml}
  # the demo's competition, one that acts on this world: position L2 on 3 held-out scenes
  - {name: CoIRL-AD l2-holdout comp, config: configs/demo.yaml}
  - {name: CoIRL-AD w/o comp, config: configs/ablations/no_competition.yaml}
  - {name: CoIRL-AD w/o wm, config: configs/ablations/coirl_wo_wm.yaml}
  - {name: CoIRL-AD pg release, config: configs/coirl.yaml, args: [--model.pg_estimator, release]}
  # train on the Singapore scenes of the train split, test on all 14 Boston scenes (none trained on)
  - {name: LAW cross-city, config: configs/law.yaml,
     args: [--data.train_cities, "[singapore]", --data.val_cities, "[boston]", --data.test_cities, "[boston]",
            --data.val_split, all_boston, --data.test_split, all_boston]}
  - {name: CoIRL-AD cross-city, config: configs/coirl.yaml,
     args: [--data.train_cities, "[singapore]", --data.val_cities, "[boston]", --data.test_cities, "[boston]",
            --data.val_split, all_boston, --data.test_split, all_boston]}
longtail: {baseline: LAW, model: CoIRL-AD}
