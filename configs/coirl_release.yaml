# base: coirl.yaml
# Everything the authors' release does, for reproducing the published table (configs/coirl.yaml is
# the method as the paper writes it; docs/fidelity.md lists every difference and its switch).
# On top of coirl.yaml (which already takes the release's architecture, L1 and depth bins):
# - the release's policy-gradient arithmetic, whose actor loss has zero gradient;
# - its reward: the ST-P3 raster collision check (unrotated ego box), no check for samples with an
#   incomplete future, the range box instead of a map term;
# - one AdamW, one gradient clip of 35 over all parameters;
# - its global batch: 8 samples an iteration (the release: 8 GPUs x 1). Here one device x 8;
#   configs/coirl_release_8gpu.yaml runs 8 GPUs x 1 (DDP averages their gradients: the same
#   update). Every count in iterations is the release's: 500 warm-up iterations, the competition
#   every 100, the EMA critic every iteration, the cosine over max_epochs x ceil(N / 8).
model:
  pg_estimator: release
  optimizer: single
  reward:
    collision_box: raster
    collision_needs_fut_valid: true
    map: false
    range_box: true
data:
  batch_size: 8
