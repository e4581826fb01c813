# base: ../coirl.yaml
# Cross-city: train on singapore-*, validate and test on boston-seaport.
data:
  train_cities: [singapore]
  val_cities: [boston]
  test_cities: [boston]
# The release's cross-city config (coirl_generalization.py) lowers the competition's lambda_min to 0.5.
trainer:
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        save_top_k: -1
        every_n_train_steps: 1000
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: coirl.callbacks.EMACritic
      init_args:
        decay: 0.9
    - class_path: coirl.callbacks.Competition
      init_args:
        every_n_steps: 100
        min_gap: 0.5
        max_gap: 10.0
        p: 0.5
        score: release
    - class_path: coirl.callbacks.CompetitionDiagnostics
      init_args:
        every_n_steps: 10
