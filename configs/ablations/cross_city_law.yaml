# base: ../law.yaml
# Cross-city LAW: train on singapore-*, validate and test on boston-seaport.
data:
  train_cities: [singapore]
  val_cities: [boston]
  test_cities: [boston]
