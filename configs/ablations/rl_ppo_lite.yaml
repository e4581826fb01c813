# base: ../coirl.yaml
# RL-methods table: PPO-lite, clipped-ratio on-policy updates inside the world model, no replay buffer.
model:
  rl_method: ppo_lite
