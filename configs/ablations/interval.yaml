# base: no_competition.yaml
# Integration table: IL-RL interval, one actor, L_IL on even and L_RL on odd iterations.
model:
  strategy: interval
