# base: ../coirl.yaml
# Main table: CoIRL-AD with past frames (the paper's CoIRL-AD dagger; the release has no code for
# it). Ours: frames T-1 and T-2 stacked with frame T on the image channels before the backbone
# (early fusion, the default model.temporal_fusion; `tokens` fuses the latent tokens instead).
data:
  num_past_frames: 2
