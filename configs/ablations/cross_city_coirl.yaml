# base: ../coirl.yaml
# Cross-city (paper appendix, generalisation): train on the singapore-* scenes of the train split,
# validate and test on every boston-seaport scene (split "all" = train + val, none trained on).
# The competition keeps the paper's lambda_min = 1 (the release's coirl_generalization.py uses
# 0.5: --competition.min_gap 0.5).
data:
  train_cities: [singapore]
  val_split: all
  val_cities: [boston]
  test_split: all
  test_cities: [boston]
