# base: ../coirl.yaml
# Causality table 'inv. AR, w/o comp' = integration table 'decouple, w/o comp':
# the callbacks of coirl.yaml without Competition.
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
    - class_path: coirl.callbacks.CompetitionDiagnostics
      init_args:
        every_n_steps: 10
