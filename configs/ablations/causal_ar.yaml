# base: ../coirl.yaml
# Causality table: CoIRL-AD (AR), forward causal mask on both actors.
model:
  il_mask: ar
  rl_mask: ar
