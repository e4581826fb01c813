# base: no_competition.yaml
# Integration table: pure RL (one RL actor; the world model still learns by alpha L_wm).
model:
  strategy: pure_rl
  deploy_actor: rl
