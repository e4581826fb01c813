# base: ../coirl.yaml
# Causality table: CoIRL-AD (no mask).
causal_mask:
  il: none
  rl: none
