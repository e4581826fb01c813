# The demo's acceptance (issues 23 and 25): configs/demo.yaml over five seeds (its IL actor against
# constant velocity on every seed), and the same with the release's decoders (model.query_decoder
# release: tgt = the queries, memory = feat + pos; seeds 0-2, as issue 23 asks) to decide which form
# the demo keeps. Run:
#   coirl experiments --plan configs/experiments/demo_check.yaml --out docs/demo_check
dataroot: data/synth-demo
preset: demo
seeds: [0, 1, 2, 3, 4]
runs:
  - {name: demo, config: configs/demo.yaml}
  - {name: demo release decoders, config: configs/demo.yaml, args: [--model.query_decoder, release], seeds: [0, 1, 2]}
baselines:
  demo: [demo release decoders]
caveats:
  - Every figure in this document predates the data-order change of issue 29 (a sampler whose training
    order is a function of (seed, epoch)); a rerun of this plan on the current code trains on another
    order and will not give these figures.
notes: |
  Machine and code: the project's 2-core Intel Xeon (KVM) machine of 2026-12-18, two runs at a
  time with --num_threads 1, training code bc4f3c6 (2129c12 after it changed only config
  comments). The demo's IL actor beats constant velocity (2.293 m) on each of the five seeds.

  The release's decoders: over seeds 0-2 their IL actor's L2 avg is higher than ours by 0.125 m
  (2.005 against 1.880; on each seed, and each of their seeds above each of ours: p = 0.100, the
  smallest the exact test gives for three seeds against three). Against all five of ours it is
  higher by 0.104 m (p = 0.143, Holm-adjusted 0.571: the table below). Neither is significant.
  The demo keeps ours (docs/demo.md): it was already the demo's form, and the release's form
  was worse on every seed it ran, which is not a significant difference but no reason to switch.
