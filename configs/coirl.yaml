# base: pieces/trainer.yaml
# base: pieces/model_paper.yaml
# base: pieces/data_paper.yaml
# CoIRL-AD (the paper's table of hyperparameters): decoupled IL and RL actors,
# backward planning (inverse causal mask) for both actors (Table causality, row 'inv. AR'), step-aware group sampling (G = 32), dreaming critic
# (gamma = 0.5, EMA 0.9), beta = 0.005, competition every k = 100 iterations.
model:
  strategy: decoupled
  rl_method: adcgs
  sampling: step_aware
  group_size: 32
  sigma_min: 0.2
  sigma_max: 5.0
  gamma: 0.5
  beta: 0.005
  rl_weight: 1.0
  critic_weight: 1.0
  reward:
    imitation: true
    imitation_on: position
    collision: true
    collision_box: oriented
    collision_agents: metric  # vehicles and humans of the metric, as the release (not barriers, cones)
    ignore_expert_collisions: true
    map: true
    ignore_expert_off_road: true  # no map penalty where the expert itself leaves the drivable area
    range_box: false
trainer:
  max_epochs: 24
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: coirl
causal_mask:  # backward planning for both actors (Table causality, row 'inv. AR')
  il: inverse
  rl: inverse
ema_critic:
  decay: 0.9
competition:
  # the release's score and thresholds: (no collision, ST-P3 raster) x mean_t exp(-||d_t - d_t^e||),
  # batch means summed over k = 100 iterations, averaged over ranks
  mode: exchange
  every_n_steps: 100
  min_gap: 1.0
  max_gap: 10.0
  p: 0.5
  score: release
  collision_protocol: raster
diagnostics:
  every_n_steps: 10
