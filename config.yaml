# lightning.pytorch==2.6.6
seed_everything: 0
trainer:
  accelerator: cpu
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: 32-true
  logger: false
  callbacks:
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: null
      filename: null
      monitor: null
      verbose: false
      save_last: true
      save_top_k: -1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: 1000
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: true
  - class_path: lightning.pytorch.callbacks.LearningRateMonitor
    init_args:
      logging_interval: step
      log_momentum: false
      log_weight_decay: false
  - class_path: coirl.callbacks.EMACritic
    init_args:
      decay: 0.9
  - class_path: coirl.callbacks.Competition
    init_args:
      every_n_steps: 100
      min_gap: 1.0
      max_gap: 10.0
      p: 0.5
      modules: null
      score: reward
  - class_path: coirl.callbacks.CompetitionDiagnostics
    init_args:
      every_n_steps: 10
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: null
      filename: null
      monitor: null
      verbose: false
      save_last: true
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: 200
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: true
  fast_dev_run: 0
  max_epochs: -1
  min_epochs: null
  max_steps: 600
  min_steps: null
  max_time: null
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: 200
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 10
  enable_checkpointing: null
  enable_progress_bar: null
  enable_model_summary: null
  accumulate_grad_batches: 1
  gradient_clip_val: null
  gradient_clip_algorithm: null
  deterministic: false
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins: null
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: null
  enable_autolog_hparams: true
  model_registry: null
model:
  backbone: small_cnn
  backbone_weights: null
  small_cnn_channels:
  - 8
  - 16
  embed_dims: 16
  num_heads: 2
  ffn_dims: 32
  dropout: 0.0
  queries_per_view: 1
  depth_bins: 4
  depth_range: 61.2
  wm_layers: 1
  critic_layers: 1
  num_past_frames: 0
  n_steps: 6
  n_modes: 3
  il_mask: inverse
  rl_mask: inverse
  sigma_min: 0.2
  sigma_max: 5.0
  strategy: decoupled
  rl_start_step: 0
  rl_method: adcgs
  sampling: step_aware
  group_size: 4
  alpha: 0.2
  gamma: 0.5
  beta: 0.005
  rl_weight: 1.0
  critic_weight: 1.0
  ppo_clip: 0.2
  cql_alpha: 1.0
  reward:
    imitation: true
    imitation_on: position
    collision: true
    collision_box: oriented
    map: true
    range_box: false
  lr: 0.001
  rl_lr: null
  weight_decay: 0.01
  backbone_lr_mult: 1.0
  warmup_steps: 2
  warmup_ratio: 0.3333333333333333
  min_lr_ratio: 0.001
  grad_clip: 35.0
  nan_policy: raise
  deploy_actor: il
  metric_protocol: raster
  metric_averaging: stp3
  test_output: /tmp/pytest-of-root/pytest-41/test_checkpoint_then_test_roun0/test.json
  log_figures: true
data:
  dataroot: /tmp/pytest-of-root/pytest-41/tiny_world0/world
  version: v1.0-synth
  cache_dir: null
  train_split: train
  val_split: val
  test_split: val
  predict_split: null
  train_cities: null
  val_cities: null
  test_cities: null
  token_file: null
  val_token_file: null
  image_size:
  - 64
  - 36
  normalize_mean:
  - 0.485
  - 0.456
  - 0.406
  normalize_std:
  - 0.229
  - 0.224
  - 0.225
  augment: false
  num_past_frames: 0
  batch_size: 2
  num_workers: 0
  synthesize: false
  synth_preset: demo
  synth_seed: 0
  image_cache: true
  image_cache_max_gb: 16.0
  max_agents: null
  seed: 0
  prepare_workers: null
test_after_fit: true
ckpt_path: /tmp/pytest-of-root/pytest-41/test_checkpoint_then_test_roun0/runs/demo/version_0/checkpoints/last.ckpt
verbose: true
weights_only: null
