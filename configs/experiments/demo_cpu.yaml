# Overlay for the experiment runner on 2 CPU cores: every row of the plan gets the demo's
# model size and data settings (configs/demo.yaml: small CNN, D = 64, frames T-1 and T with
# the camera-only ground-motion reading, sky crop) and the demo's 600 iterations of batch 8,
# with a validation every 120 iterations so that the last 20 % of the run shows whether the
# planner has converged. The rows keep their own callbacks (competition settings), strategy
# and losses. No ego status anywhere.
model:
  backbone: small_cnn
  backbone_weights: null  # random init, offline (the paper configs load ImageNet weights)
  small_cnn_channels: [8, 16, 32, 96]
  embed_dims: 64
  num_heads: 4
  ffn_dims: 128
  dropout: 0.0
  queries_per_view: 4
  depth_bins: 8
  lr: 1.0e-03
  backbone_lr_mult: 1.0
  warmup_steps: 50
  group_size: 8
  wm_layers: 1
  wm_state_grad: false
  rl_init_from_il: true
  num_past_frames: 1
  motion: ground
  log_figures: false
data:
  dataroot: data/synth-demo
  synth_preset: demo
  synthesize: true
  image_size: [192, 112]
  crop_top: 32
  augment: false
  holdout_scenes: 3  # every row trains on the same 39 scenes (the held-out 3 score the demo's competition)
  num_past_frames: 1
  batch_size: 8
  num_workers: 2
trainer:
  max_epochs: -1
  max_steps: 600
  val_check_interval: 120
  check_val_every_n_epoch: null
  log_every_n_steps: 10
