# base: coirl.yaml
# base: pieces/demo_size.yaml
# The CPU demo: full CoIRL-AD (both actors, world model, dreaming critic, competition) at the
# demo's size (pieces/demo_size.yaml) on the synthetic demo world; trains and tests in minutes on
# 2 cores. The one departure in the method: the competition ranks the actors by position L2 on the
# 3 held-out train scenes (on a small world the training batches' reward score rewards in-sample
# fit; docs/competition.md). Measurements: docs/demo.md.
data:
  train_slice_scenes: 3  # train_slice/* in TensorBoard: L2 on 3 trained scenes beside val
trainer:
  val_check_interval: 200
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: demo
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        every_n_train_steps: 200
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
competition:
  score: l2
  score_on: holdout
  gap_scale: 1.0  # thresholds 1 / 10 as measured on the l2 score (about 3.5 would match the release score's scale)
test_after_fit: true
