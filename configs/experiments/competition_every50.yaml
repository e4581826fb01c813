# The callbacks of coirl.yaml with the competition every 50 iterations (short CPU runs). The
# thresholds are sums over k iterations: gap_scale 0.5 = 50 / 100 keeps the per-sample meaning of
# the paper's 1 / 10 (calibrated for k = 100).
trainer:
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: coirl.callbacks.EMACritic
      init_args:
        decay: 0.9
    - class_path: coirl.callbacks.Competition
      init_args:
        every_n_steps: 50
        min_gap: 1.0
        max_gap: 10.0
        gap_scale: 0.5
        p: 0.5
        score: release
    - class_path: coirl.callbacks.CompetitionDiagnostics
      init_args:
        every_n_steps: 10
