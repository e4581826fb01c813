# base: no_competition.yaml
# Integration table: two-stage, L_IL pre-training then L_RL fine-tuning of the same actor from rl_start_step.
model:
  strategy: two_stage
  rl_start_step: 10000
