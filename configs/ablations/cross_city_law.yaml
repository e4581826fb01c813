# base: ../law.yaml
# Cross-city for LAW, as cross_city_coirl.yaml: train on singapore-*, test on every boston-seaport scene.
data:
  train_cities: [singapore]
  val_split: all
  val_cities: [boston]
  test_split: all
  test_cities: [boston]
