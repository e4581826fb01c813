# base: ../coirl.yaml
# Causality table 'inv. AR, w/o comp' = integration table 'decouple, w/o comp': no competition.
competition:
  mode: disabled
