# base: ../coirl.yaml
# Causality table: CoIRL-AD (no mask).
model:
  il_mask: none
  rl_mask: none
