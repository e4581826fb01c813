# The demo's size: what trains on 2 CPU cores in minutes and still learns from the cameras
# (docs/demo.md has the measurements behind every value). Shared by configs/demo.yaml and the
# experiment plans' rows (configs/experiments/demo_cpu.yaml).
# - small CNN, D = 64, 1-layer world model, G = 8: the paper's sizes do not fit 2 cores;
# - frames T-1 and T (data.num_past_frames 1) matched on the flat ground (model.motion ground):
#   the camera-only reading of the ego's speed; the sky rows cropped (data.crop_top 32);
# - wm_state_grad false: L_wm does not reach the perception through the T-3 tokens (with a random
#   small CNN it otherwise collapsed the tokens in some seeds);
# - rl_init_from_il: the RL actor starts as a copy of the IL actor, so the competition's weight
#   averaging mixes two nearby networks;
# - 3 train scenes held out (the competition's held-out score), 600 iterations of batch 8.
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
  motion: ground
  # The demo keeps our decoders, depth bins and L1 normalisation: with the release's decoders the
  # demo's IL actor was 0.125 m worse over seeds 0-2 (docs/demo.md, "The decoders"):
  query_decoder: detr
  depth_start: 1.0
  imitation_norm: valid
data:
  dataroot: data/synth-demo
  version: v1.0-synth
  synthesize: true
  synth_preset: demo
  image_size: [192, 112]
  crop_top: 32
  augment: false
  holdout_scenes: 3
  num_past_frames: 1
  batch_size: 8
  num_workers: 0  # in the main process: on 2 cores the workers' IPC cost more than they overlap (docs/performance.md)
trainer:
  max_epochs: -1
  max_steps: 600
  check_val_every_n_epoch: null
  log_every_n_steps: 10
