# The ladder's equal budget (configs/experiments/ladder.yaml): 300 iterations of batch 8 for every
# row, half the demo's 600, so that seven trained rows x 5 seeds, each driven through all 56 scenes
# of the development world, fit one working session on 2 CPU cores. Validation at 120 and 240.
trainer:
  max_steps: 300
