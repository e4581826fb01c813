# base: pieces/trainer.yaml
# base: pieces/model_paper.yaml
# base: pieces/data_paper.yaml
# LAW (the IL baseline): perception-free latent world model, no RL, 12 epochs.
model:
  strategy: pure_il
  il_mask: none
trainer:
  max_epochs: 12
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: law
