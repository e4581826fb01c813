# Overlay for the experiment runner on 2 CPU cores: the demo's model size, 300 iterations,
# competition every 50 iterations, one validation at the end, test on the full val split.
model:
  backbone: small_cnn
  backbone_weights: null  # random init, offline (the paper configs load ImageNet weights)
  small_cnn_channels: [16, 32, 64, 96]
  embed_dims: 64
  num_heads: 4
  ffn_dims: 128
  dropout: 0.0
  queries_per_view: 4
  depth_bins: 8
  lr: 1.0e-03
  backbone_lr_mult: 1.0
  warmup_steps: 30
  group_size: 16
  log_figures: false
data:
  image_size: [192, 112]
  augment: false
  batch_size: 8
  num_workers: 2
  synthesize: true
trainer:
  max_epochs: -1
  max_steps: 300
  val_check_interval: 300
  check_val_every_n_epoch: null
  limit_val_batches: 20
  log_every_n_steps: 10
