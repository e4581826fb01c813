# base: ../law.yaml
# LAW with the same temporal augmentation (2 past keyframes).
model:
  num_past_frames: 2
data:
  num_past_frames: 2
