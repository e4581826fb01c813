# base: ../coirl.yaml
# Main table: CoIRL-AD with temporal augmentation (tokens of 2 past keyframes fused).
model:
  num_past_frames: 2
data:
  num_past_frames: 2
