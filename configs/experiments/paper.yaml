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
  Stale: these numbers predate the fix of the query decoders (view queries and waypoint queries are
  now positional embeddings over a zero content stream, and the 3D position embedding enters the
  keys only, as in DETR / PETR). Before it the latent tokens barely depended on the image (std
  across samples about 1 % of the token scale), which is why every planner below sits near the
  per-command mean. On the demo world the fix moved the IL actor from 3.81 to 3.27 m L2 avg at the
  same budget. The plan has not been rerun since.

  Budget. Model size, steps and seeds are chosen so the whole plan fits 90 minutes on 2 CPU cores:
  the demo's small CNN (D = 64) instead of Swin-T, 300 iterations of batch 8 instead of 24 epochs,
  competition every 50 iterations instead of 100. The first run's minutes include synthesising and
  preparing the bench world (about 7 min); runs in seed 0 after it were slowed by other jobs on the
  same 2 cores (seed 1 shows the undisturbed times). This is far from the paper's training budget.

  What did not reproduce, and the most likely reasons:
  - CoIRL-AD does not beat LAW here (IL actor L2 3.61 vs 3.53 m, Col 10.4 vs 8.8 %). Its RL actor
    collides less than LAW (8.0 vs 8.8 %) but tracks the expert worse. After 300 iterations every
    planner, LAW included, is barely better than the per-command mean trajectory and far worse than
    constant velocity: none of them sees the ego speed, and on this world speed varies a lot. The
    comparison the paper makes needs planners that have learnt far more than this; test: the same plan
    with 10x the iterations (or the temporal variant, which sees past frames).
  - "CoIRL-AD" and "CoIRL-AD w/o comp" are identical to the last digit because the competition never
    acted: over 50 iterations the accumulated score gap stayed below min_gap = 1 in every comparison
    (competition.json in each run; the thresholds 1 / 10 were calibrated by the paper for k = 100
    iterations of accumulated scores). Test: k = 100 and more iterations, or thresholds scaled to k.
  - Where the competition did act (w/o wm, cross-city: the RL actor won and soft-merged into the IL
    actor at iterations 250-300), the IL actor got much worse (w/o wm IL L2 6.9 m). The two actors are
    initialised independently, and averaging the weights of two independently initialised networks
    is not a meaningful interpolation. Test: initialise the RL actor as a copy of the IL actor
    (model.rl_init_from_il: true) and rerun these rows.
  - Cross-city (train singapore, test boston) costs LAW little L2 here (3.90 vs 3.53 m) and its
    collision rate drops; the Boston test scenes are less crowded than the Singapore training mix,
    so the collision columns across settings are not comparable.
