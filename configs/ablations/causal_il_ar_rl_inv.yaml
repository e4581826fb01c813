# base: ../coirl.yaml
# Causality table: CoIRL-AD (IL AR + RL inv. AR).
causal_mask:
  il: ar
  rl: inverse
