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
notes: |
  Machine and code: the project's 2-core Intel Xeon (KVM) machine of 2026-12-18, two runs at a
  time with --num_threads 1, training code bc4f3c6 (2129c12 after it changed only config
  comments). The demo's IL actor beats constant velocity (2.293 m) on all five seeds; the
  release's decoders are 0.125 m worse than ours over seeds 0-2 (beyond both seed spreads), so
  the demo keeps ours (docs/demo.md).
