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
  (written after the runs: see docs/demo.md)
