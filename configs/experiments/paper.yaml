# The paper's rows on the synthetic bench world (issue "Results and cost").
# Run: coirl experiments --plan configs/experiments/paper.yaml --out docs
dataroot: data/synth-bench
preset: bench
seeds: [0, 1]
common: [configs/experiments/bench_cpu.yaml]
runs:
  - {name: LAW, config: configs/law.yaml}
  - {name: CoIRL-AD, config: configs/coirl.yaml,
     overlays: [configs/experiments/competition_every50.yaml]}
  - {name: CoIRL-AD w/o comp, config: configs/ablations/no_competition.yaml}
  - {name: CoIRL-AD w/o wm, config: configs/ablations/coirl_wo_wm.yaml,
     overlays: [configs/experiments/competition_every50.yaml]}
  - {name: LAW cross-city, config: configs/ablations/cross_city_law.yaml}
  - {name: CoIRL-AD cross-city, config: configs/ablations/cross_city_coirl.yaml,
     overlays: [configs/experiments/competition_every50.yaml]}
longtail: {baseline: LAW, model: CoIRL-AD}
notes: |
  Model size, steps and seeds are chosen so the whole plan fits 90 minutes on 2 CPU cores:
  the demo's small CNN (D = 64) instead of Swin-T, 300 iterations of batch 8 instead of
  24 epochs, competition every 50 iterations instead of 100. These are far from the paper's
  training budget; differences between rows of the size seen here are within seed noise.
