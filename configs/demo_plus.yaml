# base: coirl_plus.yaml
# base: demo.yaml
# CoIRL-AD+ at the demo's size: exactly the "combination" row of configs/experiments/rl.yaml
# (demo.yaml with coirl_plus.yaml's four keys; G = 32 as there). `coirl fit --config
# configs/demo_plus.yaml` trains it on the demo world.
model:
  group_size: 32
trainer:
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: demo_plus
