# The paper's rows on the synthetic demo world, at the demo's model size and budget
# (issue "Fresh results"). Run: coirl experiments --plan configs/experiments/paper.yaml --out docs/paper
# Every row gets configs/experiments/demo_cpu.yaml (the demo's model, data and 600 iterations,
# validation every 120); rows differ only in their own config and args, as in the paper's tables.
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2]
common: [configs/experiments/demo_cpu.yaml]
runs:
  - {name: LAW, config: configs/law.yaml}
  # LAW with CoIRL-AD's inverse causal mask on the IL actor: separates the mask from the RL side
  - {name: LAW inv. AR, config: configs/ablations/law_inv_ar.yaml}
  # the paper's competition: k = 100, thresholds 1 / 10, the release's score on the training batches
  - {name: CoIRL-AD, config: configs/coirl.yaml}
  # the demo's competition, one that acts on this world: position L2 on 3 held-out scenes
  - {name: CoIRL-AD l2-holdout comp, config: configs/demo.yaml}
  - {name: CoIRL-AD w/o comp, config: configs/ablations/no_competition.yaml}
  - {name: CoIRL-AD w/o wm, config: configs/ablations/coirl_wo_wm.yaml}
  - {name: CoIRL-AD pg release, config: configs/coirl.yaml, args: [--model.pg_estimator, release]}
  # train on the Singapore scenes of the train split, test on every Boston scene (none trained on)
  - {name: LAW cross-city, config: configs/ablations/cross_city_law.yaml}
  - {name: CoIRL-AD cross-city, config: configs/ablations/cross_city_coirl.yaml}
longtail: {baseline: LAW, model: CoIRL-AD}
claims:  # the paper's claims: deployed (IL) actors of the model row against the baseline row
  - {claim: CoIRL-AD beats LAW in-city, model: CoIRL-AD, baseline: LAW}
  - {claim: CoIRL-AD beats LAW cross-city, model: CoIRL-AD cross-city, baseline: LAW cross-city}
ablations:  # the full row against the ablated one, both actors
  - {question: the competition, full: CoIRL-AD, ablated: CoIRL-AD w/o comp}
  - {question: the world model (dreaming critic), full: CoIRL-AD, ablated: CoIRL-AD w/o wm}
  - {question: our policy gradient against the release's arithmetic, full: CoIRL-AD, ablated: CoIRL-AD pg release}
  - {question: the paper's competition against one that acts here, full: CoIRL-AD, ablated: CoIRL-AD l2-holdout comp}
  - {question: the RL actor and the competition on top of the same IL actor (inverse causal mask), full: CoIRL-AD,
     ablated: LAW inv. AR}
  - {question: the inverse causal mask on pure IL, full: LAW inv. AR, ablated: LAW}
baselines:  # each row's actors against the baseline's IL actor of the same setting
  LAW: [LAW inv. AR, CoIRL-AD, CoIRL-AD l2-holdout comp, CoIRL-AD w/o comp, CoIRL-AD w/o wm, CoIRL-AD pg release]
  LAW cross-city: [CoIRL-AD cross-city]
caveats:
  - Every figure in this document predates the data-order change of issue 29 (a sampler whose training
    order is a function of (seed, epoch)); a rerun of this plan on the current code trains on another
    order and will not give these figures.
notes: |
  Stale: these runs used training code 2b42d49 (2026-12-16). Since then the training path
  changed (the redesign, the fidelity switches of issue 23, per-iteration RNG seeding for exact
  resume, the RL instruments of issue 24), so a rerun will not give these figures bit for bit.
  (The demo-size overlay of every row keeps coirl's decoders, depth bins and L1 normalisation,
  so the rows' model form is the one they ran with.) The current RL-side plan and its verdicts are in
  docs/results.md (configs/experiments/rl.yaml).

  Budget and world. The demo world (56 scenes: 39 trained on after 3 held out, 14 validation
  scenes, 308 samples) and the demo's model (small CNN, D = 64, frames T-1 and T compared by the
  camera-only ground-motion matcher), 600 iterations of batch 8, instead of the bench world and
  Swin-T: on 2 cores it is the size at which the camera planner learns (it beats constant
  velocity), and 9 rows x 3 seeds fit about 2.5 hours. No pretrained backbone, no ego status.
  "LAW inv. AR" ran beside the plan in a second process with --num_threads 1, so the minutes
  of the runs of those hours are inflated (the figures are not: same code, same data).
  Convergence (the table below): LAW's validation L2 no longer falls over the last 20 % of the
  iterations; it rises by 1-2.5 % (2 of 3 seeds within the 2 % rule), i.e. it is flat and noisy
  at this budget, not still learning. The RL actors of the rows with the paper's competition
  drift upwards at the end (up to 12 % on a seed), while their IL actors stay flat.

  Why CoIRL-AD does not beat LAW in-city here: the inverse causal mask. CoIRL-AD's IL actor
  plans backwards (the paper's inverse causal mask), LAW's has no mask. LAW with the same mask
  ("LAW inv. AR") loses about as much as CoIRL-AD trails LAW (see the ablations), as the paper
  itself reports for pure IL (its causality table: inv. AR degrades the IL baseline). Against
  that same IL actor, the RL actor and the competition change little; the Ablations section
  gives the verdicts. With three seeds a row none of these differences is significant (the
  Verdicts section): they are the measured directions that suggest this reading, not a test of it.

  The competition at the paper's settings (the release's score on the training batches, k =
  100, thresholds 1 / 10) acted at most comparisons, and the IL actor won all but one of those
  (one RL win, CoIRL-AD w/o wm seed 2): it soft-merged the RL actor towards the IL actor, and
  the deployed IL actor almost never received anything from the RL side. With the position L2 on held-out scenes (the demo's
  competition) the RL actor won and replaced the IL actor's decoders at most comparisons.
  pg_estimator release (the authors' arithmetic, whose actor loss has no gradient) leaves the
  RL actor to its behaviour-cloning term and the competition's merges.

  What would change this:
  - CoIRL-AD with no mask on either actor, against LAW: does the RL side help an IL actor
    that plans forwards? (configs/ablations/causal_no_mask.yaml, the causality table as a
    second plan.)
  - The RL losses kept out of the shared encoder: the RL actor's policy gradient reaches the
    image encoder, which LAW's IL actor shares with nothing.
  - A pretrained backbone and the paper's budget (Swin-T, 24 epochs on nuScenes): the paper's
    margins (a few centimetres of L2) are smaller than the seed spread of a 600-iteration run.
  - The bench world (5x the scenes) at the same budget, to see whether more scenes move the
    ranking or only the spread.
