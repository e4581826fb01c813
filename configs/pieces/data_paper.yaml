# 6 cameras, 1600x900 scaled by 0.4 and padded/resized to 640x384, batch 1 per GPU.
# Real nuScenes: --data.dataroot /path/to/nuscenes --data.version v1.0-trainval --data.synthesize false
data:
  dataroot: data/synth-demo
  version: v1.0-synth
  synthesize: true
  synth_preset: demo
  train_split: train
  val_split: val
  test_split: val
  image_size: [640, 384]
  # ImageNet normalisation of RGB 0-1 pixels: the release's img_norm_cfg (mean 123.675, 116.28, 103.53,
  # std 58.395, 57.12, 57.375 on 0-255, to_rgb), what the ImageNet backbone weights expect.
  normalize_mean: [0.485, 0.456, 0.406]
  normalize_std: [0.229, 0.224, 0.225]
  # Train split only: the release's PhotoMetricDistortionMultiViewImage and GridMask (p = 0.7).
  augment: true
  photometric_distortion: true
  grid_mask_prob: 0.7
  batch_size: 1
  num_workers: 4
