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
  augment: true
  batch_size: 1
  num_workers: 4
