# base: ../coirl.yaml
# Causality table: CoIRL-AD (AR), forward causal mask on both actors.
causal_mask:
  il: ar
  rl: ar
