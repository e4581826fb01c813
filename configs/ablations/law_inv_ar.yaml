# base: ../law.yaml
# Causality table: LAW (inv. AR), the inverse causal mask set by the CausalMask callback.
trainer:
  callbacks+:
    - class_path: coirl.callbacks.CausalMask
      init_args:
        il: inverse
