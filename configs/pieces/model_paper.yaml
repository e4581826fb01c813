# The paper's model sizes (its implementation details): Swin-T last stage, D = 256, 6x6 latent tokens,
# 64 depth bins, AdamW lr 5e-5 (backbone x0.1), 500 warm-up iterations, clip 35.
model:
  backbone: swin_t
  # torchvision's ImageNet-1k weights (the release loads swin_tiny_patch4_window7_224),
  # downloaded once into the torch hub cache. Offline: a local state dict path, or null (random init).
  backbone_weights: imagenet
  embed_dims: 256
  num_heads: 8
  ffn_dims: 1024
  dropout: 0.1
  queries_per_view: 6
  depth_bins: 64
  depth_range: 61.2
  # The releases' architecture details (LAW's and CoIRL-AD's alike; docs/fidelity.md):
  query_decoder: release  # nn.TransformerDecoder, tgt = the queries (std 1), memory = feat + pos
  depth_start: 0.0  # PETR depth bins from 0 m
  backbone_dropout: 0.2  # Swin-T drop_rate: attention projection, MLP and after the patch embedding
  backbone_drop_path: 0.1
  imitation_norm: all  # mmdet's L1Loss: the masked sum over all 12 entries of a sample
  lr: 5.0e-05
  weight_decay: 0.01
  backbone_lr_mult: 0.1
  warmup_steps: 500
  warmup_ratio: 0.3333333333333333
  min_lr_ratio: 0.001
  grad_clip: 35.0
  alpha: 0.2
