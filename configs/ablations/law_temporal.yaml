# base: ../law.yaml
# Main table: LAW with past frames (the paper's LAW dagger), as coirl_temporal.yaml: frames T-1
# and T-2 stacked with frame T before the backbone (early fusion).
data:
  num_past_frames: 2
