# base: ../coirl.yaml
# Cross-city: train on singapore-*, validate and test on boston-seaport.
data:
  train_cities: [singapore]
  val_cities: [boston]
  test_cities: [boston]
