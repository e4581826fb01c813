# Test overlay: shrinks any config to a one-step CPU run on the tiny world of conftest.py.
model:
  backbone: small_cnn
  backbone_weights: null  # the paper configs load ImageNet weights; tests stay offline
  small_cnn_channels: [8, 16]
  embed_dims: 16
  num_heads: 2
  ffn_dims: 32
  dropout: 0.0
  queries_per_view: 1
  depth_bins: 4
  group_size: 4
  wm_layers: 1
  critic_layers: 1
  warmup_steps: 2
data:
  image_size: [64, 36]
  batch_size: 2
  num_workers: 0
  augment: false
  synthesize: false
  train_slice_scenes: 0  # the tiny world has too few train scenes for the demo's slice
trainer:
  accelerator: cpu
  devices: 1
  strategy: auto
  precision: 32-true
  fast_dev_run: 1
