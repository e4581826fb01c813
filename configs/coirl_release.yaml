# base: coirl.yaml
# Everything the authors' release does, for reproducing the published table (configs/coirl.yaml is
# the method as the paper writes it; docs/fidelity.md lists every difference and its switch).
# On top of coirl.yaml (which already takes the release's architecture, L1 and depth bins):
# - the release's policy-gradient arithmetic, whose actor loss has zero gradient;
# - its reward: the ST-P3 raster collision check (unrotated ego box), no check for samples with an
#   incomplete future, the range box instead of a map term;
# - one AdamW, one gradient clip of 35 over all parameters.
model:
  pg_estimator: release
  optimizer: single
  reward:
    collision_box: raster
    collision_needs_fut_valid: true
    map: false
    range_box: true
