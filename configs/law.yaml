# base: pieces/trainer.yaml
# base: pieces/model_paper.yaml
# base: pieces/data_paper.yaml
# LAW (the IL baseline): perception-free latent world model, no RL. 24 epochs, as CoIRL-AD: the
# paper's comparison trains both for 24 (its training-time table; LAW's own release used 12).
model:
  strategy: pure_il
trainer:
  max_epochs: 24
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: law
