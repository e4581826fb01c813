# base: no_competition.yaml
# Integration table: loss merging, one actor trained by L_IL + L_RL.
model:
  strategy: loss_merging
