# base: ../law.yaml
# Causality table: LAW (inv. AR), the inverse causal mask on LAW's one (IL) actor.
causal_mask:
  il: inverse
