# base: ../coirl.yaml
# Causality table: CoIRL-AD (IL AR + RL inv. AR).
model:
  il_mask: ar
  rl_mask: inverse
